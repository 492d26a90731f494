"""Fault injection: every way found to get bad data into a dataset ends in a clear error, a repair with a
warning, or a healed shard; never in exit code 0 with bad data. Real Blender renders, real HDF5 shards."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml

from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.dataset_spec.config import load_config
from xsection_toolkit.pipelines import synthetic
from xsection_toolkit.pipelines.validate import validate_dataset

pytestmark = pytest.mark.blender

#: Two shards of one sample each: the smallest dataset that has a shard to damage and one to keep.
TINY = {
    "objects": {"type": "embedded", "names": ["tomato_soup_can"]},
    "views_per_object": 2,
    "samples_per_shard": 1,
    "image": {"width": 320, "height": 240, "intrinsics": "nyu"},
    "background": {"type": "procedural", "count": 2},
    "render": {"samples": 2, "denoise": False},
    "camera": {"distance_m": [0.3, 0.5]},
    "validation_fraction": 0.0,
}


def write_config(folder: Path, **changes) -> Path:
    cfg = json.loads(json.dumps(TINY))
    cfg.update(changes)
    path = folder / "config.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def xsection(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "xsection_toolkit.cli", *args], capture_output=True, text=True)


def read_fields(path: Path) -> dict:
    with h5py.File(path, "r") as h5:
        return {f.name: h5[f.name][()] for f in spec.FIELDS}


def flip_pixel(path: Path, field: str = "thickness", where=(0, 40, 60)) -> None:
    """Change one value of a shard in place, attributes untouched (what bit rot or a stray write does)."""
    with h5py.File(path, "r+") as h5:
        data = h5[field][()]
        data[where] = data[where] + 0.25 if data.dtype.kind == "f" else data[where] ^ 1
        h5[field][...] = data


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, renderer):
    root = tmp_path_factory.mktemp("tiny")
    config = load_config(write_config(root))
    synthetic.run(config, root / "data", progress=False, renderer=renderer)
    return root / "data", config


# -- shard integrity ---------------------------------------------------------------------------------------


def test_rerun_heals_a_shard_changed_in_place(tiny, tmp_path, renderer):
    root, config = tiny
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    shard = copy / "shards" / "shard-00001.h5"
    before = read_fields(shard)
    kept_mtime = (copy / "shards" / "shard-00000.h5").stat().st_mtime_ns
    flip_pixel(shard)
    report = synthetic.run(config, copy, progress=False, renderer=renderer)
    assert report["samples_rendered"] == 1  # the damaged shard, and only it, was rendered again
    assert (copy / "shards" / "shard-00000.h5").stat().st_mtime_ns == kept_mtime
    after = read_fields(shard)
    for name, value in before.items():
        np.testing.assert_array_equal(np.nan_to_num(after[name]) if value.dtype.kind == "f" else after[name],
                                      np.nan_to_num(value) if value.dtype.kind == "f" else value, err_msg=name)
    manifest = spec.read_manifest(copy)
    assert manifest["shards"][1]["sha256"] == spec.sha256_file(shard)
    assert validate_dataset(copy).ok


def test_validate_names_the_changed_shard_and_field(tiny, tmp_path):
    root, _ = tiny
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    shard = copy / "shards" / "shard-00000.h5"
    flip_pixel(shard, "depth")
    # Even a manifest that adopted the changed file's checksum does not launder it.
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["shards"][0]["sha256"] = spec.sha256_file(shard)
    (copy / "manifest.json").write_text(json.dumps(manifest))
    report = validate_dataset(copy)
    assert report.problems == [f"{shard}: 'depth': data differ from the content checksum written with the shard "
                               f"(changed or corrupt)"]
    r = xsection("validate", str(copy))
    assert r.returncode == 1 and "'depth': data differ" in r.stdout


def test_manifest_refuses_a_shard_whose_data_changed(tiny, tmp_path):
    root, config = tiny
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    flip_pixel(copy / "shards" / "shard-00000.h5", "rgb", (0, 10, 10, 1))
    with pytest.raises(spec.SpecError, match=r"shard-00000.h5: data differ .*\['rgb'\]"):
        spec.manifest_entry(copy / "shards" / "shard-00000.h5")


# -- crops that respect the silhouette -----------------------------------------------------------------------


def test_synthetic_crops_keep_thickness_and_depth_on_their_side_of_the_silhouette(tiny):
    root, config = tiny
    for path in spec.shard_paths(root):
        f = read_fields(path)
        for i in range(len(f["mask"])):
            m = f["mask"][i] == 1
            assert np.count_nonzero(f["thickness"][i][~m]) == 0, f"{path.name} sample {i}: thickness off the mask"
            depth = f["depth"][i]
            obj_far = depth[m].max()
            bg = depth[~m]
            # The composite puts the background at least min_gap_m behind the object; a blended edge pixel
            # would sit between the two.
            halo = (bg > 0) & (bg < obj_far + config["compose"]["min_gap_m"] - 1e-4)
            assert not halo.any(), f"{path.name} sample {i}: {halo.sum()} background pixels at mixed depths"


# -- validate per sample ---------------------------------------------------------------------------------


def rewrite_shard(root: Path, shard: int, change) -> Path:
    """Write a shard again through ``write_shard`` with ``change(samples)`` applied and the manifest updated:
    a pipeline bug that writes bad data with valid checksums, which only the per-sample checks can catch."""
    path = spec.shard_paths(root)[shard]
    with h5py.File(path, "r") as h5:
        samples = [spec.read_sample(h5, r) for r in range(int(h5.attrs["num_samples"]))]
        attrs = {k: v for k, v in h5.attrs.items() if k not in ("content_sha256", "field_sha256")}
        cw, ch = int(h5.attrs["crop_width"]), int(h5.attrs["crop_height"])
    change(samples)
    digest = spec.write_shard(path, samples, attrs, cw, ch)
    manifest = json.loads((root / spec.MANIFEST).read_text())
    manifest["shards"][shard]["sha256"] = digest
    (root / spec.MANIFEST).write_text(json.dumps(manifest))
    return path


@pytest.fixture
def copy_of_tiny(tiny, tmp_path):
    root, _ = tiny
    shutil.copytree(root, tmp_path / "copy")
    return tmp_path / "copy"


def test_validate_reports_thickness_outside_the_mask(copy_of_tiny):
    def ring(samples):
        m = samples[0]["mask"]
        ys, xs = np.nonzero(m == 0)
        samples[0]["thickness"][ys[:3], xs[:3]] = 0.02

    path = rewrite_shard(copy_of_tiny, 1, ring)
    report = validate_dataset(copy_of_tiny)
    assert report.problems == [f"{path}: 'thickness' non-zero outside the mask in samples [0] (3 px)"]


def test_validate_reports_a_mask_without_thickness(copy_of_tiny):
    gaps = []

    def open_mesh(samples):  # what an open mesh leaves: the far side of the ray finds no exit
        m = samples[0]["mask"] == 1
        ys, xs = np.nonzero(m)
        samples[0]["thickness"][ys[: len(ys) // 2], xs[: len(ys) // 2]] = 0.0
        gaps.append(((samples[0]["thickness"] == 0) & m).sum() / m.sum())

    path = rewrite_shard(copy_of_tiny, 0, open_mesh)
    report = validate_dataset(copy_of_tiny)
    assert report.problems == [f"{path}: 'thickness' 0 on more than 10% of the mask in samples [0] "
                               f"(worst {gaps[0]:.0%})"]


def test_validate_reports_an_object_without_depth(copy_of_tiny):
    def no_depth(samples):
        samples[0]["depth"][samples[0]["mask"] == 1] = 0.0

    path = rewrite_shard(copy_of_tiny, 0, no_depth)
    report = validate_dataset(copy_of_tiny)
    assert report.problems == [f"{path}: 'depth' 0 on more than 50% of the mask in samples [0] (worst 100%)"]


# -- meshes ------------------------------------------------------------------------------------------------

W, H = 160, 120
K = [[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]]


def camera_at(eye, target=(0.0, 0.0, 0.0)) -> list:
    from xsection_toolkit.dataset_spec.camera import look_at

    return look_at(list(eye), list(target)).tolist()


def one_object_scene(mesh: Path, eye=(0.25, -0.3, 0.3)):
    from xsection_toolkit.dataset_spec.scene import scene_from_dict

    return scene_from_dict({"camera": {"K": K, "width": W, "height": H, "world_from_camera": camera_at(eye)},
                            "objects": [{"mesh": str(mesh), "world_from_object": np.eye(4).tolist()}],
                            "lights": [{"type": "point", "position": [0.4, -0.4, 0.8], "intensity": 40.0}],
                            "render": {"samples": 2, "seed": 1, "denoise": False}}, source="fault scene")


def inside_out_box():
    import trimesh

    box = trimesh.creation.box((0.1, 0.08, 0.06))
    return trimesh.Trimesh(box.vertices, box.faces[:, ::-1], process=False)


def open_box():
    import trimesh

    box = trimesh.creation.box((0.1, 0.08, 0.06))
    top = np.flatnonzero(box.face_normals[:, 2] > 0.5)  # the two triangles of the lid
    return trimesh.Trimesh(box.vertices, np.delete(box.faces, top, axis=0), process=False)


def test_inside_out_mesh_is_flipped_and_rendered_with_a_warning(renderer, tmp_path):
    from xsection_toolkit.dataset_spec.meshes import check_solid, is_closed_solid, read_mesh

    path = tmp_path / "inverted.ply"
    inside_out_box().export(path)
    check = check_solid(read_mesh(path))
    assert check.closed and check.inside_out and not is_closed_solid(read_mesh(path))
    res = renderer.render(one_object_scene(path))
    on = res.instance == 1
    assert on.sum() > 500  # before the fix: instance 0 wherever the RGB showed the box
    assert np.all(res.depth[on] > 0.3) and res.thickness[on].mean() > 0.03
    assert res.stats["backface_first_px"] == 0
    assert res.warnings == [f"objects[0] ({path}): mesh is closed but inside-out (normals point inwards); "
                            f"its faces were flipped"]


def test_back_face_first_pixels_are_a_warning_naming_the_object(renderer, tmp_path):
    path = tmp_path / "lidless.ply"
    open_box().export(path)
    res = renderer.render(one_object_scene(path, eye=(0.0, 0.0, 0.4)))  # looking down into the open box
    n = res.stats["objects"][0]["backface_first_px"]
    assert n > 100
    assert f"objects[0] ({path}): {n} pixels see a back face first (open or inside-out mesh, or the camera " \
           f"inside it); depth, instance and thickness are 0 there" in res.warnings
    assert any(w.startswith(f"objects[0] ({path}): mesh is not watertight (open: 4 boundary edges in 1 hole(s))")
               for w in res.warnings)


def mesh_folder(tmp_path: Path, **meshes) -> Path:
    import trimesh

    folder = tmp_path / "meshes"
    folder.mkdir()
    trimesh.creation.box((0.08, 0.06, 0.05)).export(folder / "good.ply")
    for name, mesh in meshes.items():
        mesh.export(folder / f"{name}.ply")
    return folder


def folder_config(tmp_path: Path, folder: Path, **objects) -> dict:
    return load_config(write_config(tmp_path, objects={"type": "folder", "root": str(folder), **objects},
                                    views_per_object=1, samples_per_shard=2))


def test_open_mesh_stops_a_thickness_dataset_naming_file_and_holes(tmp_path):
    from xsection_toolkit.pipelines.objects import ObjectSourceError

    folder = mesh_folder(tmp_path, lidless=open_box())
    config = folder_config(tmp_path, folder)
    with pytest.raises(ObjectSourceError) as err:
        synthetic.SyntheticDataset(config)
    assert str(err.value) == (f"{folder / 'lidless.ply'}: field 'objects': mesh of object 'lidless' is not a closed "
                              f"solid (open: 4 boundary edges in 1 hole(s)); thickness is undefined on it. Fix the "
                              f"mesh, or set objects.repair to 'fill' or 'skip'")
    r = xsection("dataset", "--config", str(write_config(tmp_path, objects={"type": "folder", "root": str(folder)})),
                 "--out", str(tmp_path / "out"), "--quiet")
    assert r.returncode == 2 and "lidless.ply" in r.stderr and "4 boundary edges" in r.stderr
    assert not any((tmp_path / "out").rglob("*.h5"))


def test_open_mesh_skipped_or_filled_on_request_with_warnings_in_the_manifest(tmp_path, renderer, monkeypatch):
    folder = mesh_folder(tmp_path, lidless=open_box(), inverted=inside_out_box())
    lidless = folder / "lidless.ply"
    skip = folder_config(tmp_path, folder, repair="skip")
    report = synthetic.run(skip, tmp_path / "skip", progress=False, renderer=renderer)
    manifest = spec.read_manifest(tmp_path / "skip")
    assert manifest["object_names"] == ["good", "inverted"] and report["num_samples"] == 2
    assert f"{lidless}: object 'lidless' skipped (objects.repair: skip): open: 4 boundary edges in 1 hole(s)" \
        in manifest["warnings"]
    # The inside-out box is rendered the right way out, and the warning says so twice over: at load, and
    # from the renderer.
    assert f"{folder / 'inverted.ply'}: mesh is closed but inside-out (normals point inwards); its faces are " \
           f"flipped when rendered" in manifest["warnings"]
    assert any("inside-out" in w and w.startswith("objects[0]") for w in manifest["warnings"])
    assert validate_dataset(tmp_path / "skip").ok, validate_dataset(tmp_path / "skip").problems

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))  # where filled meshes go
    fill = load_config(write_config(tmp_path, objects={"type": "folder", "root": str(folder), "repair": "fill"},
                                    views_per_object=1, samples_per_shard=3))
    from xsection_toolkit.pipelines import objects as objects_mod
    from xsection_toolkit.pipelines.sources import load_object_source

    models, notes = objects_mod.check_models(load_object_source(fill["objects"]), "fill")
    filled = {m.name: m for m in models}["lidless"]
    assert filled.watertight and filled.mesh_path.parent == tmp_path / "cache" / "xsection" / "repaired"
    assert any(n.startswith(f"{lidless}: object 'lidless' was open: 4 boundary edges in 1 hole(s); holes filled")
               for n in notes)
    report = synthetic.run(fill, tmp_path / "fill", progress=False, renderer=renderer)
    assert report["num_samples"] == 3
    result = validate_dataset(tmp_path / "fill")
    assert result.ok, result.problems  # thickness on the whole mask of the filled box too


# -- bad values ----------------------------------------------------------------------------------------------


def test_nan_light_position_in_a_scene_file_names_the_field(tmp_path):
    from xsection_toolkit.dataset_spec.scene import SceneError, load_scene

    box = tmp_path / "box.ply"
    import trimesh

    trimesh.creation.box((0.1, 0.1, 0.1)).export(box)
    scene = {"camera": {"K": K, "width": W, "height": H, "world_from_camera": camera_at((0.3, 0.0, 0.3))},
             "objects": [{"mesh": "box.ply", "world_from_object": np.eye(4).tolist()}],
             "lights": [{"type": "point", "position": [0.4, float("nan"), 0.8]}]}
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(scene))  # json writes NaN, and reads it back
    with pytest.raises(SceneError) as err:
        load_scene(path)
    assert str(err.value) == f"{path}: field 'lights[0].position[1]': nan is not a finite number"
    scene["lights"][0]["position"][1] = -0.4
    scene["camera"]["K"] = [[150.0, 0.0, 200.0], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]]  # cx beyond 160 px
    path.write_text(json.dumps(scene))
    with pytest.raises(SceneError, match=r"principal point \(cx, cy\) = \(200.0, 59.5\) lies outside the 160x120 image"):
        load_scene(path)


@pytest.mark.parametrize("changes, message", [
    ({"lights": {"distance_m": [float("nan"), 2.0]}}, "field 'lights.distance_m[0]': nan is not a finite number"),
    ({"object_pose": {"scale": [2.0, 1.0]}}, "field 'object_pose.scale': low 2.0 exceeds high 1.0"),
    ({"material": {"roughness": [0.9, 0.1]}}, "field 'material.roughness': low 0.9 exceeds high 0.1"),
    ({"image": {"width": 320, "height": 240, "intrinsics": [[300.0, 0, 400.0], [0, 300.0, 120.0], [0, 0, 1]]}},
     "field 'image.intrinsics'.K: principal point (cx, cy) = (400.0, 120.0) lies outside the 320x240 image"),
])
def test_bad_config_values_name_the_field(tmp_path, changes, message):
    from xsection_toolkit.dataset_spec.config import ConfigError

    path = write_config(tmp_path, **changes)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert str(err.value) == f"{path}: {message}"


@pytest.mark.parametrize("flag", ["--views-per-object", "--samples", "--samples-per-shard"])
def test_zero_on_the_command_line_is_refused_not_ignored(tmp_path, flag):
    r = xsection("dataset", "--config", str(write_config(tmp_path)), "--out", str(tmp_path / "out"), flag, "0",
                 "--quiet")
    assert r.returncode == 2 and r.stderr.strip() == f"error: {flag} 0: must be at least 1"
    assert not (tmp_path / "out").exists()


def small_background_folder(tmp_path: Path) -> Path:
    import cv2

    folder = tmp_path / "bg"
    folder.mkdir()
    cv2.imwrite(str(folder / "room-color.png"), np.full((120, 160, 3), 90, np.uint8))
    cv2.imwrite(str(folder / "room-depth.png"), np.full((120, 160), 2000, np.uint16))
    (folder / "intrinsics.json").write_text(json.dumps({"fx": 75.0, "fy": 75.0, "cx": 79.5, "cy": 59.5}))
    return folder


def test_background_smaller_than_the_camera_is_an_error_unless_resizing_is_asked_for(tmp_path):
    from xsection_toolkit.pipelines.backgrounds import FolderBackgrounds

    folder = small_background_folder(tmp_path)
    config = load_config(write_config(tmp_path, background={"type": "folder", "root": str(folder)}))
    with pytest.raises(ValueError) as err:
        synthetic.SyntheticDataset(config)
    assert str(err.value) == (f"{FolderBackgrounds(folder).name}: room: field 'background': background frame is "
                              f"160x120, smaller than the 320x240 camera image; use backgrounds of at least the "
                              f"image size, or set background.resize: true to enlarge it")
    config = load_config(write_config(tmp_path, background={"type": "folder", "root": str(folder), "resize": True}))
    rgb, depth, _ = synthetic.SyntheticDataset(config).feed.get(0)
    assert rgb.shape == (240, 320, 3) and depth.shape == (240, 320) and np.all(depth == 2.0)


# -- killed runs ---------------------------------------------------------------------------------------------


def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _cmdline(pid: int) -> str:
    """The command line of process ``pid``; "" once it has exited (a child may end between listing and reading)."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_text()
    except OSError:
        return ""


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"  # a zombie no longer runs; whoever adopted it reaps it


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_workers_die_with_their_killed_parent_and_the_rerun_sweeps_its_temporaries(tmp_path):
    import os
    import signal
    import time

    cfg = write_config(tmp_path, views_per_object=4, render={"samples": 16, "denoise": False})
    out = tmp_path / "out"
    parent = subprocess.Popen([sys.executable, "-m", "xsection_toolkit.cli", "dataset", "--config", str(cfg),
                               "--out", str(out), "--workers", "2", "--quiet"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    workers: list[int] = []
    while time.time() < deadline and parent.poll() is None:
        workers = [c for c in _children(parent.pid) if "multiprocessing" in _cmdline(c)]
        if len([w for w in workers if "spawn_main" in _cmdline(w)]) >= 2:
            break
        time.sleep(0.2)
    assert parent.poll() is None and len(workers) >= 2, "the workers never started"
    time.sleep(3)  # into the workers' Blender start-up and rendering
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()
    deadline = time.time() + 5
    while time.time() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.1)
    assert not [w for w in workers if _alive(w)], "workers outlived their parent"
    # What a kill during a write leaves behind: temporaries of dead processes (and a live one's, to keep).
    (out / "shards").mkdir(parents=True, exist_ok=True)
    stale = out / "shards" / f"shard-00001.h5.tmp-{_dead_pid()}"
    stale.write_bytes(b"half a shard")
    live = out / "shards" / f"shard-00003.h5.tmp-{os.getpid()}"
    live.write_bytes(b"being written")
    r = xsection("dataset", "--config", str(cfg), "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    assert not stale.exists() and live.exists()
    live.unlink()
    result = validate_dataset(out)
    assert result.ok and result.samples == 4, result.problems


def test_a_killed_worker_fails_the_run_instead_of_hanging_and_the_rerun_finishes(tmp_path):
    """A worker that dies (a crash, the OOM killer) must end the run with an error, not leave it waiting."""
    import os
    import signal
    import time

    # Enough work that the run cannot end between the first rendered sample and the kill, on an idle machine too.
    cfg = write_config(tmp_path, views_per_object=12, render={"samples": 128, "denoise": False})
    out = tmp_path / "out"
    parent = subprocess.Popen([sys.executable, "-m", "xsection_toolkit.cli", "dataset", "--config", str(cfg),
                               "--out", str(out), "--workers", "2", "--quiet"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 180
    workers: list[int] = []

    def rendered() -> int:
        done = 0
        for f in (out / "progress").glob("worker-*.json"):
            try:
                done += int(json.loads(f.read_text()).get("done", 0))
            except (OSError, ValueError):
                pass  # a file being replaced
        return done

    while time.time() < deadline and parent.poll() is None:
        workers = [c for c in _children(parent.pid) if "spawn_main" in _cmdline(c)]
        if len(workers) >= 2 and rendered() >= 1:  # both up and rendering: the kill lands mid-run
            break
        time.sleep(0.1)
    assert parent.poll() is None and len(workers) >= 2, "the workers never started"
    assert rendered() < 12, "the run ended before a worker could be killed"
    os.kill(workers[0], signal.SIGKILL)
    try:
        _, err = parent.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        parent.kill()
        raise AssertionError("the run still waits for a worker that was killed") from None
    assert parent.returncode != 0
    assert "a --workers process died" in err and "rerun the same command to finish" in err, err
    r = xsection("dataset", "--config", str(cfg), "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    result = validate_dataset(out)
    assert result.ok and result.samples == 12, result.problems


# -- the output folder, the cluster tools and the counts: messages naming the flag or the path ------------------


@pytest.mark.parametrize("flag, value", [("--workers", "0"), ("--workers", "-3"), ("--slurm-tasks", "0"),
                                         ("--slurm-cpus", "0")])
def test_counts_that_cannot_run_are_refused_not_clamped(tmp_path, flag, value):
    out = tmp_path / "out"
    slurm_flags = ["--slurm"] if flag.startswith("--slurm") else []
    r = xsection("dataset", "--config", str(write_config(tmp_path)), "--out", str(out), flag, value, *slurm_flags,
                 "--quiet")
    assert r.returncode == 2 and r.stderr.strip() == f"error: {flag} {value}: must be at least 1", r.stderr
    assert not out.exists()


def test_a_file_given_as_out_is_named(tmp_path):
    out = tmp_path / "data.h5"
    out.write_text("a file")
    r = xsection("dataset", "--config", str(write_config(tmp_path)), "--out", str(out), "--quiet")
    assert r.returncode == 1 and r.stderr.strip() == f"error: --out {out}: is a file, not a folder; give a folder for the dataset", r.stderr
    r = xsection("dataset", "--config", str(write_config(tmp_path)), "--out", str(out / "sub"), "--quiet")
    assert r.returncode == 1 and f"error: --out {out / 'sub'}: " in r.stderr and "Traceback" not in r.stderr, r.stderr


class _Mount:
    """A small tmpfs mounted for a test (as root); a folder whose size or writability the test sets."""

    def __init__(self, path: Path, options: str):
        self.path = path
        path.mkdir(parents=True, exist_ok=True)
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)], capture_output=True, text=True)
        if r.returncode != 0:
            import conftest

            conftest.missing("a tmpfs mount", r.stderr.strip() or "mount failed (needs root)")

    def remount(self, options: str) -> None:
        subprocess.run(["mount", "-o", f"remount,{options}", str(self.path)], check=True)

    def close(self) -> None:
        subprocess.run(["umount", str(self.path)], check=False)


@pytest.fixture
def mount(tmp_path):
    made: list[_Mount] = []

    def make(name: str, options: str) -> _Mount:
        made.append(_Mount(tmp_path / name, options))
        return made[-1]

    yield make
    for m in reversed(made):
        m.close()


def test_a_read_only_out_is_named(tmp_path, mount):
    ro = mount("ro", "size=1m")
    (ro.path / "existing").mkdir()
    ro.remount("ro")
    cfg = str(write_config(tmp_path))
    r = xsection("dataset", "--config", cfg, "--out", str(ro.path / "new"), "--quiet")
    assert r.returncode == 1, r.stderr
    assert r.stderr.strip() == f"error: --out {ro.path / 'new'}: cannot create the folder: read-only file system", r.stderr
    r = xsection("dataset", "--config", cfg, "--out", str(ro.path / "existing"), "--quiet")
    assert r.returncode == 1, r.stderr
    assert r.stderr.strip() == f"error: --out {ro.path / 'existing'}: cannot write into the folder: read-only file system", r.stderr


def test_a_full_disk_during_the_shard_writes_is_named_and_leaves_only_complete_shards(tmp_path, mount):
    # 4 shards of about 0.13 MB each (0.4 MB asked for each: uncompressed, and the margin) into 0.6 MB: the
    # first fits, a later one does not.
    disk = mount("small", "size=600k")
    cfg = write_config(tmp_path, views_per_object=4)
    out = disk.path / "data"
    r = xsection("dataset", "--config", str(cfg), "--out", str(out), "--quiet")
    assert r.returncode == 1, r.stderr  # not a crash (HDF5 on a full disk can end the interpreter with SIGSEGV)
    assert "Traceback" not in r.stderr and "h5py" not in r.stderr, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith(f"error: {out / 'shards'}/shard-0000") and "no space left on the device" in last, last
    assert "complete shards are kept" in last and "rerun the same command" in last
    job = synthetic.job(load_config(cfg))()
    written = sorted(out.glob("shards/shard-*.h5"))
    assert 1 <= len(written) < 4, written
    from xsection_toolkit.pipelines import engine

    for p in written:
        assert engine.stale_reason(job, out, int(p.stem.split("-")[1])) is None, p
    assert not [p for p in out.rglob("*") if ".tmp-" in p.name], "temporary files left"
    assert not (out / "xsection.lock").exists()


def test_no_slurm_client_on_path_is_named(tmp_path):
    import os

    out = tmp_path / "out"
    env = {**os.environ, "PATH": str(tmp_path / "empty-bin")}
    r = subprocess.run([sys.executable, "-m", "xsection_toolkit.cli", "dataset", "--config", str(write_config(tmp_path)),
                        "--out", str(out), "--slurm", "--quiet"], capture_output=True, text=True, env=env)
    assert r.returncode == 1, r.stderr
    assert r.stderr.strip() == ("error: --slurm: sbatch, squeue, scancel not on PATH: this machine has no SLURM client; "
                                "run on the cluster's login node, or drop --slurm to render here"), r.stderr
    assert not out.exists()
