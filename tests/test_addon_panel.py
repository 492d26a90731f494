"""The Blender GUI add-on in real Blender: it registers as an add-on, launches the CLI in its own process group
with its output in a log file, follows the progress files, and Cancel ends every process of the job."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import psutil
import pytest
import yaml

from xsection_toolkit.blender_addon import panel
from xsection_toolkit.pipelines import progress
from xsection_toolkit.pipelines.validate import validate_dataset

pytestmark = pytest.mark.blender

MODULE = "xsection_toolkit.blender_addon.panel"
TINY = {"objects": {"type": "embedded", "names": ["sugar_box"]}, "views_per_object": 2, "samples_per_shard": 1,
        "image": {"width": 160, "height": 120}, "render": {"samples": 1, "denoise": False},
        "background": {"type": "procedural", "count": 2}}


@pytest.fixture
def addon(renderer):
    """The panel enabled the way Blender enables an add-on, with the toolkit's Python set in its preferences."""
    import addon_utils
    import bpy

    addon_utils.enable(MODULE, default_set=True, handle_error=None)
    prefs = bpy.context.preferences.addons[MODULE].preferences
    prefs.python = sys.executable
    try:
        yield bpy.context.scene.xsection
    finally:
        addon_utils.disable(MODULE, default_set=True)
    assert not hasattr(bpy.types.Scene, "xsection")


def follow(out: str, settings, timeout_s: float) -> None:
    """Call the timer callback as the GUI's event loop would (background Blender runs no event loop)."""
    deadline = time.time() + timeout_s
    while panel.poll_job(out, settings) is not None:
        assert time.time() < deadline, f"job still running after {timeout_s} s: {settings.status}"
        time.sleep(0.2)


def test_panel_renders_a_dataset_in_the_background_with_progress(addon, tmp_path):
    import bpy

    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    s = addon
    s.config, s.out_dir, s.preview, s.workers = str(cfg), str(tmp_path / "out"), False, 1
    assert hasattr(bpy.types, "XSECTION_PT_panel")
    assert bpy.ops.xsection.render_dataset() == {"FINISHED"}
    job = panel._jobs[s.out_dir]
    assert job.cmd[1:4] == ["-m", "xsection_toolkit", "dataset"] and job.cmd[0] == sys.executable
    assert os.getpgid(job.proc.pid) == job.proc.pid != os.getpgid(0), "the child has no process group of its own"
    follow(s.out_dir, s, 300)
    assert s.status.startswith("done: 2 samples"), s.status
    assert s.progress == 1.0 and s.progress_text.startswith("2/2 items, 2 samples"), s.progress_text
    assert validate_dataset(tmp_path / "out").ok
    assert (tmp_path / "out" / "panel.log").read_text().startswith(sys.executable)


def test_launcher_runs_a_child_with_more_than_a_mebibyte_of_output_to_the_end(addon, tmp_path):
    # The child writes 3 MiB to stderr and stdout, far beyond a pipe's 64 KiB, then a progress file as the CLI does.
    out = tmp_path / "chatty"
    script = (
        "import sys, json, os\n"
        "for i in range(1536):\n"
        "    sys.stderr.write(f'\\rrendering {i}/1536 ' + 'x' * 1000 + '\\n'); sys.stdout.write('y' * 1024)\n"
        "os.makedirs('progress', exist_ok=True)\n"
        "json.dump({'done': 1536, 'total': 1536, 'samples': 1536, 'eta_s': 0.0, 'last_error': None},"
        " open('progress/total.json', 'w'))\n")
    job = panel.launch([sys.executable, "-c", script], str(out), addon)
    follow(str(out), addon, 60)
    assert job.proc.returncode == 0
    assert addon.status.startswith("done: 1536 samples"), addon.status
    assert (out / "panel.log").stat().st_size > 3_000_000


def test_cancel_with_two_workers_leaves_no_process(addon, tmp_path):
    cfg = tmp_path / "slow.yaml"
    cfg.write_text(yaml.safe_dump({**TINY, "views_per_object": 40, "image": {"width": 320, "height": 240},
                                   "render": {"samples": 64, "denoise": False}}))
    out = tmp_path / "cancelled"
    cmd = panel.build_command(sys.executable, str(cfg), str(out), 2, False)
    job = panel.launch(cmd, str(out), addon)
    deadline = time.time() + 240
    while len(progress.read_tasks(out)) < 2:
        assert job.poll() is None, (out / "panel.log").read_text()[-2000:]
        assert time.time() < deadline, "the two workers never started"
        time.sleep(0.2)
    tree = psutil.Process(job.proc.pid).children(recursive=True)
    worker_pids = {t["pid"] for t in progress.read_tasks(out)}
    assert worker_pids <= {p.pid for p in tree} and len(tree) >= 2
    assert panel.cancel(str(out), grace_s=5.0)
    follow(str(out), addon, 10)
    assert addon.status.startswith("cancelled"), addon.status
    survivors = []
    for p in [psutil.Process(job.proc.pid) if psutil.pid_exists(job.proc.pid) else None, *tree]:
        try:
            if p is not None and p.status() != psutil.STATUS_ZOMBIE:
                survivors.append((p.pid, p.name(), p.status()))
        except psutil.NoSuchProcess:
            pass
    assert not survivors, f"processes of the cancelled job still run: {survivors}"
    assert not job.group_alive()


def test_python_check_names_what_is_missing(tmp_path):
    assert panel.check_python(sys.executable) is None
    missing = panel.check_python(str(tmp_path / "no" / "python"))
    assert "not found" in missing and str(tmp_path / "no" / "python") in missing
    # An interpreter that exists but sees no site-packages, so the toolkit is not importable from it.
    no_site = tmp_path / "python-no-site"
    no_site.write_text(f'#!/bin/sh\nexec {sys.executable} -S "$@"\n')
    no_site.chmod(0o755)
    msg = panel.check_python(str(no_site))
    assert "No module named 'xsection_toolkit'" in msg and "pip install" in msg and str(no_site) in msg
    hang = tmp_path / "slow-python"
    hang.write_text("#!/bin/sh\nsleep 30\n")
    hang.chmod(0o755)
    t = time.time()
    assert "did not finish" in panel.check_python(str(hang), timeout_s=1.0)
    assert time.time() - t < 10


def test_defaults_do_not_depend_on_where_the_addon_lives(tmp_path):
    repo = tmp_path / "checkout"
    (repo / ".venv" / "bin").mkdir(parents=True)
    (repo / ".venv" / "bin" / "python").write_text("")
    assert panel.detect_python(str(repo)) == str(repo / ".venv" / "bin" / "python")
    script = tmp_path / "xsection"
    script.write_text(f"#!{sys.executable}\nimport sys\n")
    assert panel.python_of_script(str(script)) == sys.executable
    assert panel.default_out_dir("") == str(Path.home() / "xsection" / "dataset")
    assert panel.default_out_dir(str(tmp_path / "scenes" / "a.blend")) == str(tmp_path / "scenes" / "xsection_dataset")
    cmd = panel.build_command("py", "", "/data/out", 2, True, "0 3")
    assert cmd == ["py", "-m", "xsection_toolkit", "dataset", "--out", "/data/out", "--workers", "2", "--quiet",
                   "--shards", "0", "3", "--preview"]


def test_progress_text_reads_the_cli_aggregate(tmp_path):
    (tmp_path / "progress").mkdir()
    (tmp_path / "progress" / "total.json").write_text(json.dumps(
        {"done": 30, "total": 120, "samples": 30, "eta_s": 75.0, "last_error": None}))
    factor, text = panel.progress_text(panel.read_total(str(tmp_path)))
    assert factor == 0.25 and text == "30/120 items, 30 samples, ETA 1:15"
    assert panel.progress_text(None) == (0.0, "starting")
