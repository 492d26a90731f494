"""The panel as a Blender 4.2+ extension: the zip builds and validates with Blender's own extension tool,
installs from disk into a fresh Blender user folder, and the installed add-on renders a dataset."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
import zipfile
from pathlib import Path

import pytest
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import build_addon  # noqa: E402

from xsection_toolkit.pipelines.validate import validate_dataset  # noqa: E402

pytestmark = pytest.mark.blender


@pytest.fixture(scope="module")
def addon_zip(tmp_path_factory) -> Path:
    return build_addon.build(tmp_path_factory.mktemp("addon"))


def test_zip_builds_and_validates_with_blenders_tool(addon_zip):
    assert addon_zip.name == "xsection_dataset-0.1.0.zip"
    with zipfile.ZipFile(addon_zip) as z:
        names = z.namelist()
    assert sorted(names) == ["__init__.py", "blender_manifest.toml"], names
    r = build_addon.run_tool("validate", str(addon_zip))
    assert r.returncode == 0, r.stdout + r.stderr


def test_a_manifest_error_fails_the_build_and_names_the_field(tmp_path):
    src = tmp_path / "panel"
    shutil.copytree(build_addon.SOURCE, src, ignore=shutil.ignore_patterns("__pycache__"))
    manifest = src / "blender_manifest.toml"
    manifest.write_text(manifest.read_text().replace('blender_version_min = "4.2.0"', 'blender_version_min = "4.x"'))
    with pytest.raises(SystemExit, match="blender_version_min"):
        build_addon.build(tmp_path / "out", source=src)
    assert not list((tmp_path / "out").glob("*.zip"))


def test_installed_from_disk_the_addon_renders_a_dataset(addon_zip, tmp_path):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump({"objects": {"type": "embedded", "names": ["sugar_box"]}, "views_per_object": 1,
                                   "samples_per_shard": 1, "image": {"width": 160, "height": 120},
                                   "render": {"samples": 1, "denoise": False},
                                   "background": {"type": "procedural", "count": 1}}))
    out = tmp_path / "out"
    # A fresh Blender (the bpy module in a new process) with an empty user folder, as on a stock install.
    script = textwrap.dedent(f"""
        import sys, time
        import bpy
        r = bpy.ops.extensions.package_install_files(filepath={str(addon_zip)!r}, repo="user_default",
                                                     enable_on_install=True)
        assert r == {{"FINISHED"}}, r
        name = "bl_ext.user_default.xsection_dataset"
        prefs = bpy.context.preferences.addons[name].preferences
        prefs.python = {sys.executable!r}
        assert bpy.ops.xsection.check_python() == {{"FINISHED"}} and prefs.check_message == "ok"
        s = bpy.context.scene.xsection
        s.config, s.out_dir, s.preview = {str(cfg)!r}, {str(out)!r}, False
        assert bpy.ops.xsection.render_dataset() == {{"FINISHED"}}
        panel = sys.modules[name]
        job = panel.scene_job(bpy.context.scene)
        bpy.ops.wm.read_homefile()  # File > New: the installed add-on keeps following its run
        assert panel.on_load_post in bpy.app.handlers.load_post and panel.scene_job(bpy.context.scene) is job
        deadline = time.time() + 240
        while not job.ended and time.time() < deadline:
            assert bpy.app.timers.is_registered(panel.poll_jobs)
            panel.poll_jobs()
            time.sleep(0.2)
        print("STATUS", panel.scene_job(bpy.context.scene).status)
    """)
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(tmp_path / "blender-user")}
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=400, env=env,
                       cwd=tmp_path, check=False)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "STATUS done: 1 samples" in r.stdout, r.stdout[-2000:]
    assert (tmp_path / "blender-user" / "extensions" / "user_default" / "xsection_dataset" / "__init__.py").exists()
    assert validate_dataset(out).ok
