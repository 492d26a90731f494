"""X-Section toolkit: the render core (``renderer``) and a Blender GUI panel.

The panel (3D Viewport > Sidebar > X-Section) drives the same pipeline as the command line: it starts
``python -m xsection_toolkit.cli dataset ...`` in a background process and follows its progress, so the add-on never
imports the orchestration and Blender's UI stays responsive. Install by pointing Blender's add-on path at
this repository (or zip the folder); set the Python interpreter of the project's environment in the panel.
"""

# No "from __future__ import annotations": Blender reads bpy.props annotations as live objects.
import json
import shlex
import subprocess
from pathlib import Path

bl_info = {
    "name": "X-Section dataset generator",
    "author": "X-Section toolkit developers",
    "version": (0, 1, 0),
    "blender": (4, 2, 0),
    "location": "3D Viewport > Sidebar > X-Section",
    "description": "Render RGB, depth, silhouette and cross-sectional thickness datasets",
    "category": "Render",
}

REPO = Path(__file__).resolve().parents[2]
_jobs: dict[str, subprocess.Popen] = {}


def default_python() -> str:
    venv = REPO / ".venv" / "bin" / "python"
    return str(venv) if venv.exists() else "python3"


def build_command(python: str, config: str, out: str, workers: int, preview: bool, shards: str = "") -> list[str]:
    """The CLI invocation the panel runs (also what a user would type)."""
    cmd = [python, "-m", "xsection_toolkit.cli", "dataset", "--out", out, "--workers", str(max(1, workers))]
    if config:
        cmd += ["--config", config]
    if shards.strip():
        cmd += ["--shards", *shards.split()]
    if preview:
        cmd.append("--preview")
    return cmd


def progress_of(out: str) -> str:
    """A one-line status from the dataset folder: complete shards and the manifest, if written."""
    root = Path(out)
    shards = sorted((root / "shards").glob("shard-*.h5")) if root.exists() else []
    manifest = root / "manifest.json"
    if manifest.exists():
        m = json.loads(manifest.read_text())
        return f"{m['num_samples']} samples in {len(m['shards'])}/{m['planned_shards']} shards"
    return f"{len(shards)} shards complete"


def poll_job(key: str, settings) -> float | None:
    """Timer callback: update the status; returns the next interval, or None when the job has ended."""
    proc = _jobs.get(key)
    if proc is None:
        return None
    code = proc.poll()
    if code is None:
        settings.status = f"running: {progress_of(settings.out_dir)}"
        return 1.0
    _jobs.pop(key, None)
    err = proc.stderr.read().strip().splitlines()[-1:] if proc.stderr else []
    settings.status = (f"done: {progress_of(settings.out_dir)}" if code == 0
                       else f"failed (exit {code}): {err[0] if err else 'see the console'}")
    return None


def register() -> None:
    import bpy

    class XSectionSettings(bpy.types.PropertyGroup):
        python: bpy.props.StringProperty(name="Python", description="interpreter of the environment with xsection installed",
                                         default=default_python(), subtype="FILE_PATH")
        config: bpy.props.StringProperty(name="Config", description="dataset config YAML (empty: the embedded default)",
                                         default=str(REPO / "configs" / "default.yaml"), subtype="FILE_PATH")
        out_dir: bpy.props.StringProperty(name="Output", default=str(REPO / "out" / "dataset"), subtype="DIR_PATH")
        workers: bpy.props.IntProperty(name="Workers", default=1, min=1, max=64)
        shards: bpy.props.StringProperty(name="Shards", description="space-separated shard indices (empty: all)")
        preview: bpy.props.BoolProperty(name="Contact sheet", default=True)
        status: bpy.props.StringProperty(name="Status", default="idle")

    class XSECTION_OT_render_dataset(bpy.types.Operator):
        """Render the dataset in a background process"""

        bl_idname = "xsection.render_dataset"
        bl_label = "Render dataset"

        def execute(self, context):
            s = context.scene.xsection
            key = s.out_dir
            if key in _jobs and _jobs[key].poll() is None:
                self.report({"WARNING"}, "a job for this output folder is still running")
                return {"CANCELLED"}
            cmd = build_command(bpy.path.abspath(s.python), bpy.path.abspath(s.config), bpy.path.abspath(s.out_dir),
                                s.workers, s.preview, s.shards)
            _jobs[key] = subprocess.Popen(cmd, cwd=str(REPO), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            s.status = "started: " + shlex.join(cmd)
            bpy.app.timers.register(lambda: poll_job(key, s), first_interval=1.0)
            return {"FINISHED"}

    class XSECTION_OT_cancel(bpy.types.Operator):
        """Stop the running job (complete shards are kept; a rerun finishes the rest)"""

        bl_idname = "xsection.cancel"
        bl_label = "Cancel"

        def execute(self, context):
            s = context.scene.xsection
            proc = _jobs.pop(s.out_dir, None)
            if proc is not None and proc.poll() is None:
                proc.terminate()
            s.status = f"cancelled: {progress_of(s.out_dir)}"
            return {"FINISHED"}

    class XSECTION_PT_panel(bpy.types.Panel):
        bl_label = "X-Section"
        bl_space_type = "VIEW_3D"
        bl_region_type = "UI"
        bl_category = "X-Section"

        def draw(self, context):
            s = context.scene.xsection
            col = self.layout.column()
            for name in ("python", "config", "out_dir", "workers", "shards", "preview"):
                col.prop(s, name)
            row = col.row()
            row.operator(XSECTION_OT_render_dataset.bl_idname)
            row.operator(XSECTION_OT_cancel.bl_idname)
            col.label(text=s.status)

    global _classes
    _classes = (XSectionSettings, XSECTION_OT_render_dataset, XSECTION_OT_cancel, XSECTION_PT_panel)
    for cls in _classes:
        bpy.utils.register_class(cls)
    bpy.types.Scene.xsection = bpy.props.PointerProperty(type=XSectionSettings)


_classes: tuple = ()


def unregister() -> None:
    import bpy

    for proc in _jobs.values():
        if proc.poll() is None:
            proc.terminate()
    _jobs.clear()
    del bpy.types.Scene.xsection
    for cls in reversed(_classes):
        bpy.utils.unregister_class(cls)
