"""Shared fixtures. bpy's state is process-global, so the whole test session shares one Blender session.

Optional parts (torch, Open3D with its libusb, a SLURM cluster) are skipped where they are missing, except under
``XSECTION_REQUIRE_ALL=1`` (CI sets it: it installs all of them), where a missing part is a failure, so a broken
install step cannot pass as a green run of skips.
"""

import importlib
import os

import pytest

REQUIRE_ALL = os.environ.get("XSECTION_REQUIRE_ALL") == "1"
if REQUIRE_ALL:
    os.environ["XSECTION_REQUIRE_SLURM"] = "1"  # the cluster test's own switch, folded into this one


def missing(what: str, why: str) -> None:
    """Skip the calling test (or module) because ``what`` is unavailable; fail instead under XSECTION_REQUIRE_ALL."""
    if REQUIRE_ALL:
        pytest.fail(f"XSECTION_REQUIRE_ALL=1 but {what} is unavailable: {why}", pytrace=False)
    pytest.skip(f"{what} is unavailable: {why}", allow_module_level=True)


def require(module: str, hint: str = ""):
    """Import and return ``module``; a failed import (ImportError, or OSError for a missing shared library such as
    Open3D's libusb) skips locally and fails under XSECTION_REQUIRE_ALL."""
    try:
        return importlib.import_module(module)
    except Exception as exc:  # noqa: BLE001 - ImportError or OSError from a native dependency
        missing(module, f"{type(exc).__name__}: {exc}" + (f" ({hint})" if hint else ""))


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Under XSECTION_REQUIRE_ALL no test may skip, whatever skipped it (a stray importorskip, a skip marker)."""
    outcome = yield
    report = outcome.get_result()
    if REQUIRE_ALL and report.skipped and not hasattr(report, "wasxfail"):
        report.outcome = "failed"
        report.longrepr = f"XSECTION_REQUIRE_ALL=1 forbids skips: {report.longrepr}"


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    report = outcome.get_result()
    if REQUIRE_ALL and report.skipped:
        report.outcome = "failed"
        report.longrepr = f"XSECTION_REQUIRE_ALL=1 forbids skips: {report.longrepr}"


@pytest.fixture(scope="session")
def renderer():
    from xsection_toolkit.blender_addon.renderer import BlenderRenderer

    r = BlenderRenderer()
    yield r
    r.close()
