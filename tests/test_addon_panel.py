"""The Blender GUI add-on: registers in real Blender and its operator drives the CLI in a background process."""

from __future__ import annotations

import sys
import time

import pytest
import yaml

from xsection_toolkit.blender_addon import panel
from xsection_toolkit.pipelines.validate import validate_dataset

pytestmark = pytest.mark.blender


def test_panel_registers_and_renders_a_dataset_in_the_background(renderer, tmp_path):
    import bpy

    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump({"objects": {"type": "embedded", "names": ["sugar_box"]}, "views_per_object": 2,
                                   "samples_per_shard": 2, "image": {"width": 320, "height": 240},
                                   "render": {"samples": 2, "denoise": False}, "background": {"type": "procedural", "count": 2}}))
    panel.register()
    try:
        assert hasattr(bpy.types, "XSECTION_PT_panel")
        s = bpy.context.scene.xsection
        s.python, s.config, s.out_dir, s.preview = sys.executable, str(cfg), str(tmp_path / "out"), False
        cmd = panel.build_command(s.python, s.config, s.out_dir, s.workers, s.preview, "0")
        assert cmd[1:5] == ["-m", "xsection_toolkit.cli", "dataset", "--out"] and cmd[-2:] == ["--shards", "0"]
        assert bpy.ops.xsection.render_dataset() == {"FINISHED"}
        assert s.status.startswith("started: ")
        key = s.out_dir
        deadline = time.time() + 180
        # Background Blender runs no event loop, so call the timer callback the GUI would call.
        while panel.poll_job(key, s) is not None and time.time() < deadline:
            time.sleep(0.5)
        assert s.status.startswith("done: 2 samples"), s.status
        assert validate_dataset(tmp_path / "out").ok
    finally:
        panel.unregister()
    assert not hasattr(bpy.types.Scene, "xsection")
