"""Shared fixtures. bpy's state is process-global, so the whole test session shares one Blender session."""

import pytest


@pytest.fixture(scope="session")
def renderer():
    from xsection_toolkit.blender_addon.renderer import BlenderRenderer

    r = BlenderRenderer()
    yield r
    r.close()
