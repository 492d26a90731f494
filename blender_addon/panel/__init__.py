"""X-Section dataset generator: a Blender panel that launches the installed toolkit's CLI.

The panel (3D Viewport > Sidebar > X-Section) runs ``PYTHON -m xsection_toolkit dataset ...`` in a background
process with the interpreter of an environment where the toolkit is installed (an add-on preference,
auto-detected where possible and checked on the spot), and follows the run through the progress files the
engine writes into the output folder (``OUT/progress/total.json``). The child's output goes to
``OUT/panel.log``, never to a pipe, so a long, chatty job cannot block on a full pipe. The child gets its own
process group, and Cancel ends the whole group (the CLI, its worker processes, their Blender sessions).

A run's state (its process, status, progress) lives in a module-level registry keyed by a job id, never in
Blender data: Undo and File > New / Open free and replace the scenes, and a timer that kept a pointer into one
would write into freed memory. One module-level timer (persistent, and registered again by a persistent
``load_post`` handler) follows every running job; the panel shows the job of its scene's output folder, else the
newest job, so a run started before a file load still reports its result. Relative paths (``//`` or plain) count
from the .blend file's folder, or the current folder while the file is unsaved, and reach the child absolute.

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
import uuid
from pathlib import Path

LOG_NAME = "panel.log"
PROGRESS_TOTAL = Path("progress") / "total.json"  # written by the CLI (pipelines/progress.py)
CHECK_TIMEOUT_S = 20.0
CANCEL_GRACE_S = 5.0
POLL_INTERVAL_S = 0.5
KEEP_ENDED = 8  # ended jobs kept for the panel to show
_jobs: dict = {}  # job id -> Job, oldest first; the only home of a run's state (see the module docstring)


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


def resolve_path(path: str, blend_path: str = "", cwd: str = "") -> str:
    """An absolute, normalised ``path`` that means the same from any folder (the child runs in the output folder).

    ``//`` (Blender's relative-to-the-file prefix, as ``bpy.path.abspath`` reads it) and any other relative path
    count from the folder of the .blend file ``blend_path``, or from ``cwd`` (default: the current folder) while
    the file is unsaved; ``~`` is the home folder.
    """
    if path.startswith("//"):
        path = path[2:]
    path = os.path.expanduser(path)
    if not os.path.isabs(path):
        base = os.path.dirname(os.path.abspath(blend_path)) if blend_path else (cwd or os.getcwd())
        path = os.path.join(base, path)
    return os.path.normpath(path)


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
    """One run of the CLI and all the panel shows of it: a child in its own session (process group) with its
    output in ``OUT/panel.log``, and its ``status``, ``progress`` (0-1), ``progress_text`` and ``last_error``.

    Made by :func:`launch`, which keeps it in the registry under ``id``. ``ended`` once the child has exited
    (``returncode``) or when it could not start (``proc`` None, the reason in ``status``).
    """

    def __init__(self, cmd: list[str], out: str):
        self.id = uuid.uuid4().hex[:12]
        self.cmd, self.out = list(cmd), out
        self.log_path = Path(out) / LOG_NAME
        self.proc: subprocess.Popen | None = None
        self.pgid = 0
        self.cancelled = self.ended = False
        self.returncode: int | None = None
        self.status, self.progress, self.progress_text, self.last_error = "started", 0.0, "starting", ""

    def start(self) -> None:
        """Start the child; OSError (the output folder cannot be made or written) leaves nothing running."""
        Path(self.out).mkdir(parents=True, exist_ok=True)
        # A stale aggregate from an earlier run must not show as this run's progress.
        (Path(self.out) / PROGRESS_TOTAL).unlink(missing_ok=True)
        with open(self.log_path, "wb") as log:
            log.write((shlex.join(self.cmd) + "\n").encode())
            log.flush()
            self.proc = subprocess.Popen(self.cmd, cwd=self.out, stdin=subprocess.DEVNULL, stdout=log,
                                         stderr=subprocess.STDOUT, start_new_session=True)
        self.pgid = self.proc.pid  # a new session's leader: its pid is the group id

    def fail(self, message: str) -> None:
        """End a job that never ran, with ``message`` as its status."""
        self.ended, self.status = True, f"failed: {message}"

    def poll(self) -> int | None:
        """The child's exit code, or None while it runs (or never started)."""
        return self.proc.poll() if self.proc is not None else self.returncode

    def update(self) -> bool:
        """Read the child's exit code and the progress files into the status; True once the job has ended."""
        if self.ended:
            return True
        code = self.proc.poll()
        total = read_total(self.out)
        self.progress, self.progress_text = progress_text(total)
        self.last_error = (total or {}).get("last_error") or ""
        if code is None:
            self.status = "running"
            return False
        self.ended, self.returncode = True, code
        if code == 0:
            self.progress = 1.0
            self.status = f"done: {(total or {}).get('samples', 0)} samples rendered; log in {self.log_path}"
        elif self.cancelled:
            self.status = "cancelled (complete shards are kept; Render again finishes the rest)"
        else:
            last = log_tail(self.log_path)
            self.status = f"failed (exit {code}): {last[0] + '; ' if last else ''}log in {self.log_path}"
        # The console hears of the end even when no panel is open to show it.
        print(f"X-Section dataset {self.out}: {self.status}", flush=True)
        return True

    def group_alive(self) -> bool:
        """Whether any process of the job's group still runs (zombies waiting for their reaper do not count)."""
        if self.proc is None:
            return False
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
        if self.proc is None:
            return
        self.cancelled = True
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(self.pgid, sig)
            except ProcessLookupError:
                break
            if self._wait_group(grace_s):
                break
        self.proc.poll()


def job_for(out: str) -> Job | None:
    """The newest job of output folder ``out`` (an absolute path, as :func:`resolve_path` gives), or None."""
    for job in reversed(_jobs.values()):
        if job.out == out:
            return job
    return None


def shown_job(out: str) -> Job | None:
    """The job the panel shows for a scene whose output folder is ``out``: that folder's newest job, else the
    newest job of all (a run started before Undo or a file load changed the scene's settings)."""
    return job_for(out) or (next(reversed(_jobs.values())) if _jobs else None)


def running() -> list[Job]:
    """The jobs that have not ended yet."""
    return [job for job in _jobs.values() if not job.ended]


def _redraw() -> None:
    import bpy

    # Looked up afresh on every call: a window manager kept from before a file load is freed memory.
    wm = getattr(bpy.context, "window_manager", None)
    for window in (wm.windows if wm is not None else []):
        screen = window.screen
        for area in (screen.areas if screen else []):
            if area.type == "VIEW_3D":
                area.tag_redraw()


def poll_jobs() -> float | None:
    """The timer callback: update every running job, redraw; the next interval, or None once none runs.

    It holds no Blender data between calls, so it is safe after Undo and file loads.
    """
    for job in running():
        job.update()
    _redraw()
    return POLL_INTERVAL_S if running() else None


def ensure_timer() -> None:
    """Register :func:`poll_jobs` as a timer while any job runs, unless it is registered already."""
    import bpy

    if running() and not bpy.app.timers.is_registered(poll_jobs):
        bpy.app.timers.register(poll_jobs, first_interval=POLL_INTERVAL_S, persistent=True)


def on_load_post(*_args) -> None:
    """``load_post`` handler (made persistent by :func:`register`): follow running jobs in the newly loaded file.

    The timer is persistent too; this also covers a timer that was dropped (a Blender that drops timers on
    load, or an add-on that cleared them).
    """
    ensure_timer()
    _redraw()


def _prune() -> None:
    ended = [key for key, job in _jobs.items() if job.ended]
    for key in ended[:max(len(ended) - KEEP_ENDED, 0)]:
        del _jobs[key]


def launch(cmd: list[str], out: str) -> Job:
    """Start ``cmd`` for output folder ``out`` and follow it with the timer (the panel's Render button).

    The job is in the registry either way; when the folder cannot be made or written it has ended with a
    ``status`` naming the folder and the reason, and ``proc`` is None.
    """
    job = Job(cmd, out)
    _jobs[job.id] = job
    try:
        job.start()
    except OSError as exc:
        where = "" if exc.filename in (None, out) else f" ({exc.filename})"
        job.fail(f"cannot write the output folder {out}{where}: {exc.strerror or exc}")
    _prune()
    if not job.ended:
        ensure_timer()
    return job


def record_failure(out: str, message: str) -> Job:
    """An ended job that never ran, so the panel shows why Render refused (``status`` is ``failed: message``)."""
    job = Job([], out)
    job.fail(message)
    _jobs[job.id] = job
    _prune()
    return job


def cancel(job_id: str, grace_s: float = CANCEL_GRACE_S) -> bool:
    """Cancel the job ``job_id``; False if it is unknown or not running. The timer reports it as cancelled."""
    job = _jobs.get(job_id)
    if job is None or job.proc is None or job.poll() is not None:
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


def scene_out_dir(scene) -> str:
    """The absolute output folder of ``scene``'s settings (empty: :func:`default_out_dir`)."""
    import bpy

    s = scene.xsection
    return resolve_path(bpy.path.abspath(s.out_dir), bpy.data.filepath) if s.out_dir else default_out_dir(bpy.data.filepath)


def scene_job(scene) -> Job | None:
    """The job the panel shows for ``scene`` (see :func:`shown_job`)."""
    return shown_job(scene_out_dir(scene))


def register() -> None:
    """Register the preferences, the scene settings, the operators, the panel, and the ``load_post`` handler."""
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

    # Blender 4.5+ warns when a "//" path is set on a path property that does not declare it; 4.2 lacks the flag.
    rel = {"PATH_SUPPORTS_BLEND_RELATIVE"} if "is_path_supports_blend_relative" in bpy.types.Property.bl_rna.properties \
        else set()

    # Only the user's inputs live in the scene; a run's state is in the module's registry (module docstring).
    class XSectionSettings(bpy.types.PropertyGroup):
        config: bpy.props.StringProperty(
            name="Config", subtype="FILE_PATH", options=rel,
            description="dataset config YAML (empty: the embedded default); relative paths count from the .blend "
                        "file's folder, or the current folder while the file is unsaved")
        out_dir: bpy.props.StringProperty(
            name="Output", subtype="DIR_PATH", options=rel,
            description="dataset folder (empty: next to the .blend file, else ~/xsection/dataset); relative paths "
                        "count from the .blend file's folder, or the current folder while the file is unsaved")
        workers: bpy.props.IntProperty(name="Workers", default=1, min=1, max=64)
        shards: bpy.props.StringProperty(name="Shards", description="space-separated shard indices (empty: all)")
        preview: bpy.props.BoolProperty(name="Contact sheet", default=True)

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

        def refuse(self, out: str, problem: str):
            record_failure(out, problem)
            self.report({"ERROR"}, problem)
            return {"CANCELLED"}

        def execute(self, context):
            s = context.scene.xsection
            out = scene_out_dir(context.scene)
            job = job_for(out)
            if job is not None and not job.update():  # update: a child that just exited no longer blocks
                self.report({"WARNING"}, f"a job for {out} is still running")
                return {"CANCELLED"}
            config = resolve_path(bpy.path.abspath(s.config), bpy.data.filepath) if s.config else ""
            if config and not Path(config).is_file():
                return self.refuse(out, f"config file {config} not found")
            python = bpy.path.abspath(toolkit_python(context))
            problem = check_python(python)
            if problem:
                return self.refuse(out, problem)
            job = launch(build_command(python, config, out, s.workers, s.preview, s.shards), out)
            if job.proc is None:
                self.report({"ERROR"}, job.status)
                return {"CANCELLED"}
            self.report({"INFO"}, "started: " + shlex.join(job.cmd))
            return {"FINISHED"}

    class XSECTION_OT_cancel(bpy.types.Operator):
        """Stop the running job and its workers (complete shards are kept; a rerun finishes the rest)"""

        bl_idname = "xsection.cancel"
        bl_label = "Cancel"

        def execute(self, context):
            job = scene_job(context.scene)
            if job is None or not cancel(job.id):
                self.report({"INFO"}, "no job is running")
                return {"CANCELLED"}
            return {"FINISHED"}

    class XSECTION_PT_panel(bpy.types.Panel):
        bl_label = "X-Section"
        bl_space_type = "VIEW_3D"
        bl_region_type = "UI"
        bl_category = "X-Section"

        def draw(self, context):
            s = context.scene.xsection
            out = scene_out_dir(context.scene)
            col = self.layout.column()
            for name in ("config", "out_dir", "workers", "shards", "preview"):
                col.prop(s, name)
            if not s.out_dir:
                col.label(text=f"output: {out}")
            row = col.row()
            row.operator(XSECTION_OT_render_dataset.bl_idname)
            row.operator(XSECTION_OT_cancel.bl_idname)
            job = shown_job(out)
            if job is None:
                col.label(text="idle")
                return
            if job.out != out:
                col.label(text=f"run of {job.out}:")
            if job.proc is not None:
                col.progress(factor=job.progress, text=job.progress_text or "starting", type="BAR")
            col.label(text=job.status, icon="ERROR" if job.status.startswith("failed") else "NONE")
            if job.last_error:
                col.label(text=job.last_error, icon="ERROR")

    global _classes
    _classes = (XSectionPreferences, XSectionSettings, XSECTION_OT_check_python, XSECTION_OT_render_dataset,
                XSECTION_OT_cancel, XSECTION_PT_panel)
    for cls in _classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.xsection = bpy.props.PointerProperty(type=XSectionSettings)
    if on_load_post not in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.append(bpy.app.handlers.persistent(on_load_post))


def unregister() -> None:
    """Cancel running jobs and unregister everything :func:`register` registered."""
    import bpy

    for job in running():
        job.cancel()
    _jobs.clear()
    if bpy.app.timers.is_registered(poll_jobs):
        bpy.app.timers.unregister(poll_jobs)
    while on_load_post in bpy.app.handlers.load_post:
        bpy.app.handlers.load_post.remove(on_load_post)
    del bpy.types.Scene.xsection
    for cls in reversed(_classes):
        bpy.utils.unregister_class(cls)
