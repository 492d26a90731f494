"""The optional-part switch: a missing part skips locally and fails under XSECTION_REQUIRE_ALL=1 (CI)."""

import os
import subprocess
import sys
from pathlib import Path

import conftest
import pytest


def test_missing_module_skips_locally(monkeypatch):
    monkeypatch.setattr(conftest, "REQUIRE_ALL", False)
    with pytest.raises(pytest.skip.Exception, match="no_such_module_xsection is unavailable: ModuleNotFoundError"):
        conftest.require("no_such_module_xsection")


def test_missing_module_fails_under_require_all(monkeypatch):
    monkeypatch.setattr(conftest, "REQUIRE_ALL", True)
    with pytest.raises(pytest.fail.Exception, match="XSECTION_REQUIRE_ALL=1 but no_such_module_xsection"):
        conftest.require("no_such_module_xsection")


def test_present_module_is_returned():
    assert conftest.require("numpy").__name__ == "numpy"


@pytest.mark.slow  # starts a pytest process (6 s): make test only
def test_any_skip_fails_under_require_all(tmp_path):
    """The hooks turn a skip from anywhere (a marker, a stray importorskip at module level) into a failure."""
    (tmp_path / "conftest.py").write_text(Path(conftest.__file__).read_text())
    (tmp_path / "test_a.py").write_text("import pytest\n\n@pytest.mark.skip(reason='x')\ndef test_skipped():\n    pass\n")
    (tmp_path / "test_b.py").write_text("import pytest\npytest.importorskip('no_such_module_xsection')\n")

    def run(env):
        return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(tmp_path)],
                              capture_output=True, text=True, env=env, cwd=tmp_path)

    base = {k: v for k, v in os.environ.items() if not k.startswith("XSECTION_REQUIRE")}
    local = run(base)
    assert local.returncode == 0 and "2 skipped" in local.stdout, local.stdout
    ci = run({**base, "XSECTION_REQUIRE_ALL": "1"})
    assert ci.returncode != 0 and "forbids skips" in ci.stdout and "no_such_module_xsection" in ci.stdout, ci.stdout
    (tmp_path / "test_b.py").unlink()
    ci = run({**base, "XSECTION_REQUIRE_ALL": "1"})
    assert ci.returncode == 1 and "1 error" in ci.stdout and "forbids skips" in ci.stdout, ci.stdout
