"""Shared fixtures. bpy's state is process-global, so the whole test session shares one Blender session.

Optional parts (torch, Open3D with its libusb, a SLURM cluster) are skipped where they are missing, except under
``XSECTION_REQUIRE_ALL=1`` (CI sets it: it installs all of them), where a missing part is a failure, so a broken
install step cannot pass as a green run of skips.
"""

import importlib
import inspect
import os
import re
import signal

import pytest

# A session started as a background job of a non-interactive shell (`cmd &` in a script) inherits SIGINT ignored,
# and so would every process it starts: the signal tests, which send Ctrl-C to runs, would see it do nothing.
# Python's own handler is set back (children then start with the default disposition); a real Ctrl-C still works.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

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



# Fixtures that open or hand out a Blender session: any test that needs one, however indirectly, renders.
BLENDER_FIXTURES = {"renderer"}
# Optimiser steps, in a test or in any fixture it uses: the trainer's ``train(...)``, a ``.backward()``, a
# ``torch.optim`` optimiser. A forward pass of a small network is not training and stays in the fast tier.
TRAINING = re.compile(r"(?<![\w.])train\(|\.backward\(|torch\.optim\.")


def _source(func) -> str:
    try:
        return inspect.getsource(func)
    except (OSError, TypeError):
        return ""


def pytest_collection_modifyitems(config, items):
    """Mark tests by what they need, so ``make test-fast`` can leave out renders and training without every test
    file having to say so: a test whose fixture closure holds a Blender session is ``blender``; a test whose module
    imports torch at module level is ``torch``; a test that runs optimiser steps, itself or through a fixture, is
    ``train``. Module-level ``pytestmark`` lines cover what this cannot see (a subprocess that renders)."""
    sources: dict[object, bool] = {}

    def trains(func) -> bool:
        if func not in sources:
            sources[func] = bool(TRAINING.search(_source(func)))
        return sources[func]

    for item in items:
        names = set(getattr(item, "fixturenames", ()))
        if BLENDER_FIXTURES & names and not item.get_closest_marker("blender"):
            item.add_marker(pytest.mark.blender)
        module = getattr(item, "module", None)
        if getattr(getattr(module, "torch", None), "__name__", None) == "torch" and not item.get_closest_marker("torch"):
            item.add_marker(pytest.mark.torch)
        if not item.get_closest_marker("torch"):
            continue  # training needs torch; a test without it that calls a train() of its own is not training
        defs = getattr(getattr(item, "_fixtureinfo", None), "name2fixturedefs", {})
        funcs = [getattr(item, "function", None)] + [d.func for name in names for d in defs.get(name, ())]
        if any(f is not None and trains(f) for f in funcs):
            item.add_marker(pytest.mark.train)
