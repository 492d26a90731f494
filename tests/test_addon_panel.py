"""The Blender GUI add-on in real Blender: it registers as an add-on, launches the CLI in its own process group
with its output in a log file, follows the progress files, and Cancel ends every process of the job. A run's
state survives Undo and File > New / Open (checked in a Blender of its own, since a crash there would end
pytest), relative paths count from the .blend file's folder or the current folder, and a run that cannot start
or that fails says why and where its log is."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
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
    assert panel.on_load_post not in bpy.app.handlers.load_post and not bpy.app.timers.is_registered(panel.poll_jobs)


def follow(job: panel.Job, timeout_s: float) -> None:
    """Call the registered timer callback as the GUI's event loop would (background Blender runs no event loop)."""
    import bpy

    deadline = time.time() + timeout_s
    while not job.ended:
        assert bpy.app.timers.is_registered(panel.poll_jobs), "no timer follows the running job"
        panel.poll_jobs()
        assert time.time() < deadline, f"job still running after {timeout_s} s: {job.status}"
        time.sleep(0.2)


def test_panel_renders_a_dataset_with_relative_paths_from_the_current_folder(addon, tmp_path, monkeypatch):
    import bpy

    assert not bpy.data.filepath, "this test needs an unsaved file"
    (tmp_path / "tiny.yaml").write_text(yaml.safe_dump(TINY))
    monkeypatch.chdir(tmp_path)
    s = addon
    # Relative as typed; the child runs in the output folder, so they must reach it absolute.
    s.config, s.out_dir, s.preview, s.workers = "tiny.yaml", "out", False, 1
    assert hasattr(bpy.types, "XSECTION_PT_panel")
    assert bpy.ops.xsection.render_dataset() == {"FINISHED"}
    job = panel.scene_job(bpy.context.scene)
    assert job.out == str(tmp_path / "out")
    assert job.cmd[1:4] == ["-m", "xsection_toolkit", "dataset"] and job.cmd[0] == sys.executable
    assert job.cmd[job.cmd.index("--config") + 1] == str(tmp_path / "tiny.yaml")
    assert os.getpgid(job.proc.pid) == job.proc.pid != os.getpgid(0), "the child has no process group of its own"
    follow(job, 300)
    assert job.status.startswith("done: 2 samples"), job.status
    assert job.progress == 1.0 and job.progress_text.startswith("2/2 items, 2 samples"), job.progress_text
    assert validate_dataset(tmp_path / "out").ok
    assert not (tmp_path / "out" / "out").exists()
    assert (tmp_path / "out" / "panel.log").read_text().startswith(sys.executable)
    assert panel.poll_jobs() is None, "the timer would outlive the last job"


def test_resolve_path_counts_from_the_blend_files_folder_or_the_current_folder(tmp_path):
    blend = str(tmp_path / "scenes" / "a.blend")
    assert panel.resolve_path("//cfg/tiny.yaml", blend) == str(tmp_path / "scenes" / "cfg" / "tiny.yaml")
    assert panel.resolve_path("out", blend) == str(tmp_path / "scenes" / "out")
    assert panel.resolve_path("../out", blend) == str(tmp_path / "out")
    assert panel.resolve_path("out", "", cwd=str(tmp_path)) == str(tmp_path / "out")
    assert panel.resolve_path("//out", "", cwd=str(tmp_path)) == str(tmp_path / "out")
    assert panel.resolve_path(str(tmp_path / "abs"), blend) == str(tmp_path / "abs")
    assert panel.resolve_path("~/data", blend) == str(Path.home() / "data")


def test_an_unwritable_output_folder_is_an_error_naming_it_in_the_operator_and_the_panel(addon, tmp_path):
    import bpy

    (tmp_path / "tiny.yaml").write_text(yaml.safe_dump(TINY))
    (tmp_path / "blocker").write_text("a file where the output's parent folder should be")
    out = tmp_path / "blocker" / "out"  # unwritable whoever runs the test (root ignores permission bits)
    addon.config, addon.out_dir, addon.preview = str(tmp_path / "tiny.yaml"), str(out), False
    with pytest.raises(RuntimeError, match=f"cannot write the output folder {out}"):
        bpy.ops.xsection.render_dataset()
    job = panel.scene_job(bpy.context.scene)
    assert job is not None and job.out == str(out) and job.ended and job.proc is None
    assert job.status.startswith(f"failed: cannot write the output folder {out}"), job.status
    assert not bpy.app.timers.is_registered(panel.poll_jobs)


def test_a_failing_child_shows_failed_with_the_log_path(addon, tmp_path):
    import bpy

    (tmp_path / "bad.yaml").write_text("views_per_object: many\n")
    addon.config, addon.out_dir, addon.preview = str(tmp_path / "bad.yaml"), str(tmp_path / "out"), False
    assert bpy.ops.xsection.render_dataset() == {"FINISHED"}
    job = panel.scene_job(bpy.context.scene)
    follow(job, 60)
    log = tmp_path / "out" / "panel.log"
    assert job.status.startswith("failed (exit 2): "), job.status
    assert "views_per_object" in job.status and job.status.endswith(f"log in {log}"), job.status
    assert panel.scene_job(bpy.context.scene) is job


UNDO_AND_LOADS = """
import os, signal, sys, time
from pathlib import Path
import bpy
import addon_utils  # on sys.path once bpy is imported

tmp, python = Path(sys.argv[1]), sys.argv[2]
bpy.ops.wm.save_as_mainfile(filepath=str(tmp / "scenes" / "a.blend"))
addon_utils.enable("xsection_toolkit.blender_addon.panel", default_set=True, handle_error=None)
from xsection_toolkit.blender_addon import panel

bpy.context.preferences.addons["xsection_toolkit.blender_addon.panel"].preferences.python = python
s = bpy.context.scene.xsection
s.config, s.out_dir, s.preview = "//tiny.yaml", "out", False  # relative to the saved file's folder
bpy.ops.ed.undo_push(message="settings")
assert bpy.ops.xsection.render_dataset() == {"FINISHED"}
job = panel.scene_job(bpy.context.scene)
assert job.out == str(tmp / "scenes" / "out"), job.out
assert job.cmd[job.cmd.index("--config") + 1] == str(tmp / "scenes" / "tiny.yaml"), job.cmd
# The child is held stopped, so Undo and the loads happen mid-run however fast the machine renders.
os.killpg(job.pgid, signal.SIGSTOP)
print("PGID", job.pgid, flush=True)

def tick(where):
    # The timer as registered is what the event loop would call next.
    assert bpy.app.timers.is_registered(panel.poll_jobs), "no timer after " + where
    panel.poll_jobs()

try:
    s.workers = 3
    bpy.ops.ed.undo_push(message="workers")
    bpy.ops.ed.undo()  # the scene's data is replaced: the old settings are freed
    assert bpy.context.scene.xsection.workers == 1
    tick("undo")
    bpy.ops.wm.read_homefile()  # File > New mid-run
    tick("File > New")
    assert bpy.context.scene.xsection.out_dir == "" and panel.scene_job(bpy.context.scene) is job
    # A timer that a load dropped is registered again by the load_post handler.
    bpy.app.timers.unregister(panel.poll_jobs)
    bpy.ops.wm.open_mainfile(filepath=str(tmp / "scenes" / "a.blend"))  # File > Open mid-run
    tick("File > Open")
    assert job.status == "running", job.status
finally:
    os.killpg(job.pgid, signal.SIGCONT)
deadline = time.time() + 300
while not job.ended and time.time() < deadline:
    tick("a tick")
    time.sleep(0.2)
shown = panel.scene_job(bpy.context.scene)
print("STATUS", shown.status if shown else None)
addon_utils.disable("xsection_toolkit.blender_addon.panel", default_set=True)
"""


def test_a_run_survives_undo_and_file_new_and_open_and_reports_its_result(tmp_path):
    (tmp_path / "scenes").mkdir()
    (tmp_path / "scenes" / "tiny.yaml").write_text(yaml.safe_dump(TINY))
    # A Blender of its own: a timer that touched freed data would crash it (exit 139), not this test process.
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(UNDO_AND_LOADS), str(tmp_path), sys.executable],
                       capture_output=True, text=True, timeout=420, cwd=tmp_path, check=False)
    if r.returncode != 0 and "PGID " in r.stdout:  # a crashed Blender leaves its (maybe stopped) child behind
        try:
            os.killpg(int(r.stdout.split("PGID ", 1)[1].split()[0]), signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert r.returncode == 0, f"exit {r.returncode}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    assert "STATUS done: 2 samples rendered" in r.stdout, r.stdout[-3000:] + r.stderr[-2000:]
    assert validate_dataset(tmp_path / "scenes" / "out").ok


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
    job = panel.launch([sys.executable, "-c", script], str(out))
    follow(job, 60)
    assert job.proc.returncode == 0
    assert job.status.startswith("done: 1536 samples"), job.status
    assert (out / "panel.log").stat().st_size > 3_000_000


def test_cancel_with_two_workers_leaves_no_process(addon, tmp_path):
    cfg = tmp_path / "slow.yaml"
    cfg.write_text(yaml.safe_dump({**TINY, "views_per_object": 40, "image": {"width": 320, "height": 240},
                                   "render": {"samples": 64, "denoise": False}}))
    out = tmp_path / "cancelled"
    cmd = panel.build_command(sys.executable, str(cfg), str(out), 2, False)
    job = panel.launch(cmd, str(out))
    deadline = time.time() + 240
    while len(progress.read_tasks(out)) < 2:
        assert job.poll() is None, (out / "panel.log").read_text()[-2000:]
        assert time.time() < deadline, "the two workers never started"
        time.sleep(0.2)
    tree = psutil.Process(job.proc.pid).children(recursive=True)
    worker_pids = {t["pid"] for t in progress.read_tasks(out)}
    assert worker_pids <= {p.pid for p in tree} and len(tree) >= 2
    assert panel.cancel(job.id, grace_s=5.0)
    follow(job, 10)
    assert job.status.startswith("cancelled"), job.status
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
