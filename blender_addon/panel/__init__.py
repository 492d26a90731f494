"""X-Section dataset generator: a Blender panel that launches the installed toolkit's CLI.

The panel (3D Viewport > Sidebar > X-Section) runs ``PYTHON -m xsection_toolkit dataset ...`` in a background
process with the interpreter of an environment where the toolkit is installed (an add-on preference,
auto-detected where possible and checked on the spot), and follows the run through the progress files the
engine writes into the output folder (``OUT/progress/total.json``). The child's output goes to
``OUT/panel.log``, never to a pipe, so a long, chatty job cannot block on a full pipe. The child gets its own
process group, and Cancel ends the whole group (the CLI, its worker processes, their Blender sessions).

This add-on imports nothing of the toolkit: Blender's Python and the toolkit's environment are separate.
"""

# No "from __future__ import annotations": Blender reads bpy.props annotations as live objects.
import json
import os
import shlex
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

LOG_NAME = "panel.log"
PROGRESS_TOTAL = Path("progress") / "total.json"  # written by the CLI (pipelines/progress.py)
CHECK_TIMEOUT_S = 20.0
CANCEL_GRACE_S = 5.0
_jobs: dict = {}  # output folder -> Job


# ---------------------------------------------------------------------------------------------------------
# The toolkit's interpreter


def python_of_script(script: str) -> str | None:
    """The interpreter named on the ``#!`` line of a console script (what pip wrote for ``xsection``)."""
    try:
        with open(script, "rb") as fh:
            first = fh.readline(512).decode("utf-8", "replace").strip()
    except OSError:
        return None
    if not first.startswith("#!"):
        return None
    parts = shlex.split(first[2:])
    if not parts:
        return None
    if Path(parts[0]).name == "env" and len(parts) > 1:  # "#!/usr/bin/env python3"
        return shutil.which(parts[1])
    return parts[0]


def detect_python(repo: str = "") -> str:
    """The toolkit's interpreter: ``REPO/.venv`` of a configured checkout, else the interpreter of the
    ``xsection`` command on PATH, else ``python3``."""
    if repo:
        for rel in (".venv/bin/python", ".venv/Scripts/python.exe"):
            candidate = Path(repo).expanduser() / rel
            if candidate.exists():
                return str(candidate)
    script = shutil.which("xsection")
    if script:
        found = python_of_script(script)
        if found:
            return found
    return shutil.which("python3") or "python3"


def check_python(python: str, timeout_s: float = CHECK_TIMEOUT_S) -> str | None:
    """None if ``python`` can import the toolkit, else a message that names what is missing."""
    exe = shutil.which(python) if os.sep not in python else python
    if not exe or not Path(exe).exists():
        return f"Python interpreter '{python}' not found: set the toolkit's Python in the add-on preferences"
    try:
        # Run from a neutral folder: a source checkout as the current folder would make the import succeed
        # where the real child (which runs in the output folder) fails.
        r = subprocess.run([exe, "-c", "import xsection_toolkit"], capture_output=True, text=True, check=False,
                           timeout=timeout_s, stdin=subprocess.DEVNULL, cwd=tempfile.gettempdir())
    except subprocess.TimeoutExpired:
        return f"'{exe} -c \"import xsection_toolkit\"' did not finish in {timeout_s:.0f} s"
    except OSError as exc:
        return f"cannot run '{exe}': {exc}"
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or [f"exit code {r.returncode}"])[-1]
        return (f"'{exe}' cannot import the toolkit ({last}); install it into that environment "
                f"(pip install xsection-toolkit, or pip install -e REPO) or pick that environment's Python")
    return None


# ---------------------------------------------------------------------------------------------------------
# Defaults that do not depend on where Blender put the add-on


def default_out_dir(blend_path: str = "") -> str:
    """``<blend file folder>/xsection_dataset`` for a saved file, else ``~/xsection/dataset``."""
    if blend_path:
        return str(Path(blend_path).resolve().parent / "xsection_dataset")
    return str(Path.home() / "xsection" / "dataset")


def build_command(python: str, config: str, out: str, workers: int, preview: bool, shards: str = "") -> list[str]:
    """The CLI invocation the panel runs (also what a user would type); an empty config is the embedded default."""
    cmd = [python, "-m", "xsection_toolkit", "dataset", "--out", out, "--workers", str(max(1, workers)), "--quiet"]
    if config:
        cmd += ["--config", config]
    if shards.strip():
        cmd += ["--shards", *shards.split()]
    if preview:
        cmd.append("--preview")
    return cmd


# ---------------------------------------------------------------------------------------------------------
# A running job


def read_total(out: str) -> dict | None:
    """The CLI's aggregate progress (``OUT/progress/total.json``), or None before the first write."""
    try:
        return json.loads((Path(out) / PROGRESS_TOTAL).read_text())
    except (OSError, ValueError):
        return None


def format_eta(seconds) -> str:
    """``ETA m:ss`` (or ``h:mm:ss``) of a time in seconds; ``ETA --`` while unknown."""
    if seconds is None:
        return "ETA --"
    s = int(round(seconds))
    return f"ETA {s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"ETA {s // 60}:{s % 60:02d}"


def progress_text(total: dict | None) -> tuple[float, str]:
    """(bar factor 0-1, bar text) from the aggregate progress."""
    if not total or not total.get("total"):
        return 0.0, "starting"
    done, n = int(total["done"]), int(total["total"])
    return min(done / n, 1.0), f"{done}/{n} items, {total.get('samples', 0)} samples, {format_eta(total.get('eta_s'))}"


def log_tail(path: Path, lines: int = 1, max_bytes: int = 8192) -> list[str]:
    """The last non-empty lines of a log (tqdm's carriage returns split lines too)."""
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            fh.seek(max(fh.tell() - max_bytes, 0))
            text = fh.read().decode("utf-8", "replace")
    except OSError:
        return []
    return [ln.strip() for ln in text.replace("\r", "\n").splitlines() if ln.strip()][-lines:]


class Job:
    """One child CLI process in its own session (process group), its output in ``OUT/panel.log``."""

    def __init__(self, cmd: list[str], out: str):
        self.cmd, self.out = cmd, out
        Path(out).mkdir(parents=True, exist_ok=True)
        # A stale aggregate from an earlier run must not show as this run's progress.
        (Path(out) / PROGRESS_TOTAL).unlink(missing_ok=True)
        self.log_path = Path(out) / LOG_NAME
        with open(self.log_path, "wb") as log:
            log.write((shlex.join(cmd) + "\n").encode())
            log.flush()
            self.proc = subprocess.Popen(cmd, cwd=out, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                         start_new_session=True)
        self.pgid = self.proc.pid  # a new session's leader: its pid is the group id
        self.cancelled = False

    def poll(self) -> int | None:
        """The child's exit code, or None while it runs."""
        return self.proc.poll()

    def group_alive(self) -> bool:
        """Whether any process of the job's group still runs (zombies waiting for their reaper do not count)."""
        proc_root = Path("/proc")
        if proc_root.is_dir():
            for stat in proc_root.glob("[0-9]*/stat"):
                try:
                    fields = stat.read_text().rsplit(")", 1)[1].split()
                except (OSError, IndexError):
                    continue
                if int(fields[2]) == self.pgid and fields[0] != "Z":  # fields: state, ppid, pgrp, ...
                    return True
            return False
        try:
            os.killpg(self.pgid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            pass
        return True

    def _wait_group(self, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while True:
            self.proc.poll()  # reap the leader, so it does not linger as a zombie of this process
            if not self.group_alive():
                return True
            if time.monotonic() > deadline:
                return False
            time.sleep(0.05)

    def cancel(self, grace_s: float = CANCEL_GRACE_S) -> None:
        """SIGTERM to the whole group, SIGKILL to whatever is left after ``grace_s``; reaps the child."""
        self.cancelled = True
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(self.pgid, sig)
            except ProcessLookupError:
                break
            if self._wait_group(grace_s):
                break
        self.proc.poll()


def _redraw() -> None:
    import bpy

    for window in getattr(bpy.context.window_manager, "windows", []):
        screen = window.screen
        for area in (screen.areas if screen else []):
            if area.type == "VIEW_3D":
                area.tag_redraw()


def poll_job(key: str, settings) -> float | None:
    """Timer callback: update the status and the bar, redraw; returns the next interval, or None once ended."""
    job = _jobs.get(key)
    if job is None:
        return None
    code = job.poll()
    total = read_total(job.out)
    settings.progress, settings.progress_text = progress_text(total)
    settings.last_error = (total or {}).get("last_error") or ""
    if code is None:
        settings.status = "running"
        _redraw()
        return 0.5
    _jobs.pop(key, None)
    if code == 0:
        settings.progress = 1.0
        settings.status = f"done: {(total or {}).get('samples', 0)} samples rendered; log in {job.log_path}"
    elif job.cancelled:
        settings.status = "cancelled (complete shards are kept; Render again finishes the rest)"
    else:
        last = log_tail(job.log_path)
        settings.status = f"failed (exit {code}): {last[0] if last else 'see ' + str(job.log_path)}"
    _redraw()
    return None


def launch(cmd: list[str], out: str, settings) -> "Job":
    """Start ``cmd`` for output folder ``out`` and follow it with a timer (the panel's Render button)."""
    import bpy

    job = Job(cmd, out)
    _jobs[out] = job
    settings.status, settings.progress, settings.progress_text, settings.last_error = "started", 0.0, "starting", ""
    bpy.app.timers.register(lambda: poll_job(out, settings), first_interval=0.5)
    return job


def cancel(out: str, grace_s: float = CANCEL_GRACE_S) -> bool:
    """Cancel the job of ``out``; False if none runs. The timer reports it as cancelled."""
    job = _jobs.get(out)
    if job is None or job.poll() is not None:
        return False
    job.cancel(grace_s)
    return True


# ---------------------------------------------------------------------------------------------------------
# Blender classes

_classes: tuple = ()


def preferences(context):
    """The add-on's preferences, or None when this module was registered without being enabled as an add-on."""
    addon = context.preferences.addons.get(__package__)
    return addon.preferences if addon else None


def toolkit_python(context) -> str:
    """The interpreter the panel runs: the preference if set, else :func:`detect_python`."""
    prefs = preferences(context)
    if prefs is not None and prefs.python:
        return prefs.python
    return detect_python(prefs.repo if prefs is not None else "")


def register() -> None:
    """Register the preferences, the scene settings, the operators and the panel with Blender."""
    import bpy

    def _check_on_edit(self, context):
        self.check_message = check_python(bpy.path.abspath(self.python) if self.python else detect_python(self.repo)) or "ok"

    class XSectionPreferences(bpy.types.AddonPreferences):
        bl_idname = __package__

        python: bpy.props.StringProperty(
            name="Toolkit Python", subtype="FILE_PATH", update=_check_on_edit,
            description="interpreter of the environment where xsection-toolkit is installed (empty: auto-detect)")
        repo: bpy.props.StringProperty(
            name="Toolkit checkout", subtype="DIR_PATH", update=_check_on_edit,
            description="optional: a source checkout whose .venv holds the toolkit")
        check_message: bpy.props.StringProperty(name="Check", default="")

        def draw(self, context):
            col = self.layout.column()
            col.prop(self, "python")
            col.prop(self, "repo")
            col.label(text=f"uses: {toolkit_python(context)}")
            col.operator("xsection.check_python")
            if self.check_message:
                col.label(text=self.check_message, icon="CHECKMARK" if self.check_message == "ok" else "ERROR")

    class XSectionSettings(bpy.types.PropertyGroup):
        config: bpy.props.StringProperty(name="Config", subtype="FILE_PATH",
                                         description="dataset config YAML (empty: the embedded default)")
        out_dir: bpy.props.StringProperty(name="Output", subtype="DIR_PATH",
                                          description="dataset folder (empty: next to the .blend file, else ~/xsection/dataset)")
        workers: bpy.props.IntProperty(name="Workers", default=1, min=1, max=64)
        shards: bpy.props.StringProperty(name="Shards", description="space-separated shard indices (empty: all)")
        preview: bpy.props.BoolProperty(name="Contact sheet", default=True)
        status: bpy.props.StringProperty(name="Status", default="idle")
        progress: bpy.props.FloatProperty(name="Progress", default=0.0, min=0.0, max=1.0)
        progress_text: bpy.props.StringProperty(name="Progress text", default="")
        last_error: bpy.props.StringProperty(name="Last error", default="")

    def out_dir_of(context) -> str:
        s = context.scene.xsection
        return bpy.path.abspath(s.out_dir) if s.out_dir else default_out_dir(bpy.data.filepath)

    class XSECTION_OT_check_python(bpy.types.Operator):
        """Check that the toolkit's Python can import xsection_toolkit"""

        bl_idname = "xsection.check_python"
        bl_label = "Check toolkit Python"

        def execute(self, context):
            python = toolkit_python(context)
            problem = check_python(bpy.path.abspath(python))
            prefs = preferences(context)
            if prefs is not None:
                prefs.check_message = problem or "ok"
            if problem:
                self.report({"ERROR"}, problem)
                return {"CANCELLED"}
            self.report({"INFO"}, f"{python}: xsection_toolkit imports")
            return {"FINISHED"}

    class XSECTION_OT_render_dataset(bpy.types.Operator):
        """Render the dataset in a background process"""

        bl_idname = "xsection.render_dataset"
        bl_label = "Render dataset"

        def execute(self, context):
            s = context.scene.xsection
            out = out_dir_of(context)
            if out in _jobs and _jobs[out].poll() is None:
                self.report({"WARNING"}, "a job for this output folder is still running")
                return {"CANCELLED"}
            python = bpy.path.abspath(toolkit_python(context))
            problem = check_python(python)
            if problem:
                s.status = problem
                self.report({"ERROR"}, problem)
                return {"CANCELLED"}
            cmd = build_command(python, bpy.path.abspath(s.config) if s.config else "", out, s.workers, s.preview,
                                s.shards)
            launch(cmd, out, s)
            self.report({"INFO"}, "started: " + shlex.join(cmd))
            return {"FINISHED"}

    class XSECTION_OT_cancel(bpy.types.Operator):
        """Stop the running job and its workers (complete shards are kept; a rerun finishes the rest)"""

        bl_idname = "xsection.cancel"
        bl_label = "Cancel"

        def execute(self, context):
            if not cancel(out_dir_of(context)):
                self.report({"INFO"}, "no job is running for this output folder")
                return {"CANCELLED"}
            return {"FINISHED"}

    class XSECTION_PT_panel(bpy.types.Panel):
        bl_label = "X-Section"
        bl_space_type = "VIEW_3D"
        bl_region_type = "UI"
        bl_category = "X-Section"

        def draw(self, context):
            s = context.scene.xsection
            col = self.layout.column()
            for name in ("config", "out_dir", "workers", "shards", "preview"):
                col.prop(s, name)
            if not s.out_dir:
                col.label(text=f"output: {out_dir_of(context)}")
            row = col.row()
            row.operator(XSECTION_OT_render_dataset.bl_idname)
            row.operator(XSECTION_OT_cancel.bl_idname)
            running = out_dir_of(context) in _jobs
            if running or s.progress > 0:
                col.progress(factor=s.progress, text=s.progress_text or "starting", type="BAR")
            col.label(text=s.status)
            if s.last_error:
                col.label(text=s.last_error, icon="ERROR")

    global _classes
    _classes = (XSectionPreferences, XSectionSettings, XSECTION_OT_check_python, XSECTION_OT_render_dataset,
                XSECTION_OT_cancel, XSECTION_PT_panel)
    for cls in _classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.xsection = bpy.props.PointerProperty(type=XSectionSettings)


def unregister() -> None:
    """Cancel running jobs and unregister everything :func:`register` registered."""
    import bpy

    for job in list(_jobs.values()):
        if job.poll() is None:
            job.cancel()
    _jobs.clear()
    del bpy.types.Scene.xsection
    for cls in reversed(_classes):
        bpy.utils.unregister_class(cls)
