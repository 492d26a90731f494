"""More hostile inputs and mistakes: meshes that lie about being solid, a validator that looked at medians, sizes
the network cannot take, a trainer that trusted a rejected dataset, concurrent writers, and flags that allocate.

No Blender: meshes are written by hand here, shards are the toy trainer's analytic crops, the rest stops before
anything renders.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from xsection_toolkit.dataset_spec.camera import look_at
from xsection_toolkit.dataset_spec.raycast import raycast, raycast_intervals
from xsection_toolkit.pipelines import objects

# -- 1. meshes that lie about being solid --------------------------------------------------------------------

BOX = 0.1  # metres, the side of each box
SHIFT = (0.05, 0.03, 0.02)  # the second box's offset: the two overlap in a 5 x 7 x 8 cm block


def box_corners(centre) -> np.ndarray:
    c = np.asarray(centre, float)
    return np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * BOX / 2 + c


# Outward triangles of a cube whose corners are numbered x * 4 + y * 2 + z (x, y, z in {0, 1}).
CUBE_FACES = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                       [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])


def two_boxes() -> tuple[np.ndarray, np.ndarray]:
    """(vertices (16, 3) float64 m, faces (24, 3) int) of two overlapping cubes in one mesh."""
    verts = np.concatenate([box_corners((0, 0, 0)), box_corners(SHIFT)])
    return verts, np.concatenate([CUBE_FACES, CUBE_FACES + 8])


def write_obj(path: Path, verts: np.ndarray, faces: np.ndarray) -> Path:
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in verts] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_ply(path: Path, verts: np.ndarray, faces: np.ndarray) -> Path:
    head = ["ply", "format ascii 1.0", f"element vertex {len(verts)}", "property float x", "property float y",
            "property float z", f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    body = [f"{x:.9g} {y:.9g} {z:.9g}" for x, y, z in verts] + [f"3 {a} {b} {c}" for a, b, c in faces]
    path.write_text("\n".join(head + body) + "\n")
    return path


def test_the_hand_written_cube_is_a_closed_outward_solid(tmp_path):
    from xsection_toolkit.dataset_spec.meshes import check_solid, find_overlaps, read_mesh

    mesh = read_mesh(write_obj(tmp_path / "cube.obj", box_corners((0, 0, 0)), CUBE_FACES))
    assert check_solid(mesh).solid and find_overlaps(mesh) is None
    assert mesh.volume == pytest.approx(BOX ** 3)


CAM_W, CAM_H = 48, 36
CAM_K = np.array([[70.0, 0.0, 23.5], [0.0, 70.0, 17.5], [0.0, 0.0, 1.0]])


def thickness_seen(meshes: list[trimesh.Trimesh], eye) -> tuple[np.ndarray, np.ndarray]:
    """(first-exit thickness (H, W) m of the meshes, thickness (H, W) m of the union of the solids they enclose)."""
    pose = look_at(np.asarray(eye, float), np.asarray(SHIFT, float) / 2)
    first = raycast(meshes, CAM_K, CAM_W, CAM_H, pose).thickness
    union = raycast_intervals(meshes, CAM_K, CAM_W, CAM_H, pose, 2)[:, :, 0]
    return first, (union[..., 1] - union[..., 0]).reshape(CAM_H, CAM_W)


@pytest.mark.parametrize("suffix", ["obj", "ply"])
def test_overlapping_shells_are_found_and_replaced_by_their_union(tmp_path, suffix):
    root = tmp_path / "meshes"
    root.mkdir()
    verts, faces = two_boxes()
    path = (write_obj if suffix == "obj" else write_ply)(root / f"boxes.{suffix}", verts, faces)
    a = trimesh.Trimesh(box_corners((0, 0, 0)), CUBE_FACES, process=False)
    b = trimesh.Trimesh(box_corners(SHIFT), CUBE_FACES, process=False)
    eye = (0.35, -0.25, 0.3)
    as_loaded, union = thickness_seen([trimesh.load(str(path), force="mesh", process=False)], eye)
    truth = thickness_seen([a, b], eye)[1]
    assert np.abs(union - truth).max() < 1e-6, np.abs(union - truth).max()
    on = truth > 0
    assert on.mean() > 0.2
    assert (np.abs(as_loaded - truth) > 0.01)[on].mean() > 0.1  # the lie: a ray's first exit is inside the union

    [model] = objects.mesh_folder_objects(root)
    assert model.watertight and "shells 0 and 1 overlap" in model.overlap, model
    kept, notes = objects.check_models([model], "error", cache_dir=tmp_path / "repaired")
    [fixed] = kept
    assert fixed.mesh_path.parent == tmp_path / "repaired" and fixed.texture_path is None
    assert len(notes) == 1 and notes[0].startswith(f"{path}: object 'boxes': shells 0 and 1 overlap")
    assert "boolean union" in notes[0] and str(fixed.mesh_path) in notes[0]
    repaired = trimesh.load(str(fixed.mesh_path), force="mesh", process=False)
    assert repaired.volume == pytest.approx(2 * BOX ** 3 - 0.05 * 0.07 * 0.08, rel=1e-4)
    seen, _ = thickness_seen([repaired], eye)
    assert np.abs(seen - truth)[on].max() < 1e-5  # float32 vertices of the union
    [again] = objects.mesh_folder_objects(fixed.mesh_path.parent)
    assert again.watertight and not again.overlap and not again.inside_out


def self_intersecting_box() -> tuple[np.ndarray, np.ndarray]:
    """A subdivided cube whose lid's middle is pushed down through its floor: one closed shell, through itself."""
    box = trimesh.creation.box((BOX, BOX, BOX)).subdivide().subdivide()
    v = np.array(box.vertices)
    lid = np.isclose(v[:, 2], BOX / 2) & (np.abs(v[:, 0]) < 0.3 * BOX) & (np.abs(v[:, 1]) < 0.3 * BOX)
    v[lid, 2] = -0.9 * BOX
    return v, np.asarray(box.faces)


def test_a_shell_through_itself_is_refused_by_name_or_skipped(tmp_path):
    root = tmp_path / "meshes"
    root.mkdir()
    path = write_obj(root / "folded.obj", *self_intersecting_box())
    [model] = objects.mesh_folder_objects(root)
    assert model.watertight and "shell 0 intersects itself" in model.overlap
    with pytest.raises(objects.ObjectSourceError, match=rf"^{path}: field 'objects': mesh of object 'folded' is "
                                                        r"not a solid: shell 0 intersects itself"):
        objects.check_models([model], "error", cache_dir=tmp_path / "repaired")
    write_obj(root / "cube.obj", box_corners((0, 0, 0)), CUBE_FACES)
    models = objects.mesh_folder_objects(root)
    kept, notes = objects.check_models(models, "skip", cache_dir=tmp_path / "repaired")
    assert [m.name for m in kept] == ["cube"]
    assert any(n.startswith(f"{path}: object 'folded' skipped (objects.repair: skip): shell 0 intersects itself")
               for n in notes), notes


def test_a_cavity_and_the_embedded_objects_are_not_overlaps(tmp_path):
    from xsection_toolkit.dataset_spec.meshes import find_overlaps, read_mesh

    inner = box_corners((0, 0, 0)) * 0.5
    verts = np.concatenate([box_corners((0, 0, 0)), inner])
    hollow = write_obj(tmp_path / "hollow.obj", verts, np.concatenate([CUBE_FACES, CUBE_FACES[:, ::-1] + 8]))
    mesh = read_mesh(hollow)
    assert mesh.volume == pytest.approx(BOX ** 3 * (1 - 0.125)) and find_overlaps(mesh) is None
    for m in objects.embedded_objects(tmp_path / "embedded"):
        assert find_overlaps(read_mesh(m.mesh_path)) is None, m.name


# -- 7. the bug classes the tests used to let through -------------------------------------------------------


def test_the_background_shift_is_measured_from_the_objects_far_side():
    """A background 2 cm behind the object's far side (and 22 cm behind its near side) must move back to
    far + min_gap; measured from the near side it would not move at all."""
    from xsection_toolkit.pipelines.compose import composite_depth

    h, w = 24, 32
    yy, xx = np.mgrid[:h, :w]
    silhouette = (np.abs(xx - 16) < 8) & (np.abs(yy - 12) < 6)
    obj = np.where(silhouette, 1.0 + 0.2 * (xx - 8) / 15, 0.0).astype(np.float32)  # near 1.0 m, far 1.2 m
    near, far = float(obj[silhouette].min()), float(obj[silhouette].max())
    assert far - near > 0.15
    background = np.full((h, w), far + 0.02, np.float32)
    gap = 0.05
    depth, shift = composite_depth(obj, silhouette, background, None, gap)
    assert shift == pytest.approx(gap - 0.02, abs=1e-6)
    assert depth[~silhouette].min() >= far + gap - 1e-6
    assert np.array_equal(depth[silhouette], obj[silhouette])


def test_prediction_and_training_give_a_crop_the_same_pixel_size(tmp_path, monkeypatch):
    """The scale-free layouts feed each crop's pixel size to the network: prediction on a frame must compute it
    as training computed it for the same crop (a toy shard's crop is its whole frame, box (0, 0, W, H))."""
    import types

    from xsection_toolkit.dataset_spec.crop import CROP_SIZE
    from xsection_toolkit.trainer import predict
    from xsection_toolkit.trainer.data import ShardDataset
    from xsection_toolkit.trainer.toydata import write_toy_dataset

    root = write_toy_dataset(tmp_path / "ds", num_shards=1, per_shard=2, val_every=0)
    train = ShardDataset(root, split=None, inputs="ds+scale")
    raw = train.read_raw(np.array([0]))
    x, _, _ = train[0]
    trained_mm = float(x[-1, 0, 0])  # the pixel-size channel, mm per crop pixel
    cw, ch = CROP_SIZE
    box = tuple(float(v) for v in raw["crop_box"][0])
    assert box == (0.0, 0.0, cw, ch)

    seen = []

    def spy(model, depth, mask, rgb=None, **kw):
        seen.append(kw["pixel_size"])
        zeros = np.zeros(depth.shape, np.float32)
        return (zeros, None) if kw.get("with_sigma") else zeros

    monkeypatch.setattr(predict, "predict_crops", spy)
    model = types.SimpleNamespace(inputs="ds+scale", uncertainty=None)
    predict.predict_frame(model, None, raw["depth"][0], masks={1: raw["mask"][0] > 0}, boxes={1: box},
                          inpaint=False, K=raw["K"][0], crop_size=CROP_SIZE)
    [px] = seen
    assert px.shape == (1,)
    assert 1000 * float(px[0]) == pytest.approx(trained_mm, rel=1e-5)
    # And both are the object's mean depth over the crop's focal length, whichever axis measures it.
    K = raw["K"][0]
    depth, mask = raw["depth"][0], (raw["mask"][0] > 0) & (raw["depth"][0] > 0)
    assert float(px[0]) == pytest.approx(depth[mask].mean() / (K[0, 0] * cw / (box[2] - box[0])), rel=1e-5)


def test_a_ycbv_object_with_no_real_depth_under_it_is_rejected():
    """A pose whose object lies where the real frame has no depth at all: every alignment statistic is NaN,
    and NaN must fail the thresholds, not pass them."""
    from xsection_toolkit.pipelines.ycbv_pipeline import YCBVConfig, alignment, alignment_failure

    h, w = 30, 40
    region = np.zeros((h, w), bool)
    region[8:22, 10:30] = True
    rendered_depth = np.where(region, 0.8, 0.0).astype(np.float32)
    instance = region.astype(np.int32)
    label = np.where(region, 7, 0)
    real = np.where(region, 0.0, 1.5).astype(np.float32)  # no real depth under the object
    a = alignment(rendered_depth, instance, 1, 7, real, label)
    assert a["iou"] == 1.0 and a["pixels"] == 0 and np.isnan(a["bad_fraction"])
    for config in (YCBVConfig(), YCBVConfig(min_align_iou=None), YCBVConfig(max_align_bad_fraction=None,
                                                                              max_align_median_m=0.01)):
        assert alignment_failure(a, config) is not None, config
    real_ok = np.where(region, 0.8, 1.5).astype(np.float32)  # the same object on its real depth passes
    assert alignment_failure(alignment(rendered_depth, instance, 1, 7, real_ok, label), YCBVConfig()) is None


# -- 3. every crop size a dataset writes is one the network takes -----------------------------------------


@pytest.mark.parametrize("size", [(64, 48), (16, 12)])
def test_the_network_takes_every_crop_size_a_dataset_writes(tmp_path, size):
    """The issue's 64x48 crop rendered fine and the trainer refused it later; the network now pads such crops to
    multiples of its stride, and its output is the crop's size, on the trainer's own input of a real shard."""
    torch = pytest.importorskip("torch")
    from xsection_toolkit.dataset_spec.crop import NETWORK_STRIDE, network_padding
    from xsection_toolkit.trainer.data import ShardDataset
    from xsection_toolkit.trainer.model import XSectionNet
    from xsection_toolkit.trainer.toydata import write_toy_dataset

    w, h = size
    left, right, top, bottom = network_padding(size)
    assert (w + left + right) % NETWORK_STRIDE == 0 and (h + top + bottom) % NETWORK_STRIDE == 0
    assert abs(left - right) <= 1 and abs(top - bottom) <= 1 and max(left + right, top + bottom) < NETWORK_STRIDE
    root = write_toy_dataset(tmp_path / "ds", num_shards=1, per_shard=2, val_every=0, width=w, height=h)
    x, _, _ = ShardDataset(root, split=None, inputs="ds+scale")[0]
    assert x.shape[-2:] == (h, w)
    model = XSectionNet("resnet18", "ds+scale", pretrained=None, uncertainty="laplace").eval()
    with torch.no_grad():
        thick, sigma = model.predict(x[None])
        padded, _ = model.forward_all(torch.nn.functional.pad(x[None], (left, right, top, bottom), mode="replicate"))
    assert thick.shape == sigma.shape == (1, 1, h, w)
    assert torch.allclose(thick, padded[..., top:top + h, left:left + w].clamp_min(0))
    assert network_padding((128, 96)) == (0, 0, 0, 0)


def test_an_empty_validation_split_is_a_warning_naming_validation_fraction():
    import warnings

    from xsection_toolkit.dataset_spec.config import load_config
    from xsection_toolkit.pipelines.plan import is_validation

    with pytest.warns(UserWarning, match=r"^<defaults>: field 'validation_fraction': 0.25 of 2 views per object "
                                         r"rounds to 0 validation views"):
        config = load_config(None, {"views_per_object": 2, "validation_fraction": 0.25})
    assert not any(is_validation(config, obj, view) for obj in range(5) for view in range(2))  # the warning's truth
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for views, fraction in ((4, 0.25), (2, 0.0)):
            config = load_config(None, {"views_per_object": views, "validation_fraction": fraction})
            assert sum(is_validation(config, 0, v) for v in range(views)) == round(views * fraction)


# -- 5. two render-scene runs on one --out ----------------------------------------------------------------

WRITER = """
import sys, time
import time
from pathlib import Path
import numpy as np
from xsection_toolkit.cli import write_render
out, go, seed = Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
arrays = {"depth": np.random.default_rng(seed).random((600, 800), dtype=np.float32), "seed": np.array(seed)}
while not go.exists():
    time.sleep(0.005)
for _ in range(4):
    write_render(out, arrays)
"""


@pytest.mark.slow  # processes or odometry: seconds each, in make test, not the fast tier
@pytest.mark.parametrize("suffix", ["npz", "h5"])
def test_two_render_scene_writes_on_one_out_leave_a_whole_file(tmp_path, suffix):
    import subprocess
    import sys

    out, go = tmp_path / f"frame.{suffix}", tmp_path / "go"
    procs = [subprocess.Popen([sys.executable, "-c", WRITER, str(out), str(go), str(seed)],
                              stderr=subprocess.PIPE, text=True) for seed in (1, 2)]
    time.sleep(1.0)  # both imported and waiting, so their writes overlap
    go.touch()
    errors = [p.communicate(timeout=120)[1] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], errors
    if suffix == "npz":
        with np.load(out) as z:
            seed, depth = int(z["seed"]), z["depth"]
    else:
        import h5py

        with h5py.File(out, "r") as h5:
            seed, depth = int(h5["seed"][()]), h5["depth"][()]
    assert seed in (1, 2)
    assert np.array_equal(depth, np.random.default_rng(seed).random((600, 800), dtype=np.float32))
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([out.name, go.name])


# -- 4. the trainer refuses a dataset validate rejects ---------------------------------------------------


def sealed_toy_dataset(root: Path) -> Path:
    """A small toy dataset (analytic ellipsoid crops), valid as written: `validate` passes it."""
    from xsection_toolkit.trainer.toydata import write_toy_dataset

    return write_toy_dataset(root, num_shards=2, per_shard=3, val_every=2, width=16, height=12)


def test_train_refuses_a_dataset_that_validate_rejects_naming_shard_and_field(tmp_path, monkeypatch, capsys):
    import h5py

    from xsection_toolkit import cli
    from xsection_toolkit.dataset_spec import shards as spec
    from xsection_toolkit.pipelines.validate import validate_dataset
    from xsection_toolkit.trainer import train as train_module

    root = sealed_toy_dataset(tmp_path / "ds")
    assert validate_dataset(root).ok
    started = []
    monkeypatch.setattr(train_module, "train", lambda config, **kw: started.append(config) or {"out": "x"})
    assert cli.main(["train", "--data", str(root), "--out", str(tmp_path / "run"), "--backbone", "resnet18"]) == 0
    assert len(started) == 1 and started[0].data == [str(root)]

    bad = root / spec.SHARD_DIR / spec.shard_name(1)
    with h5py.File(bad, "a") as h5:
        h5["thickness"][0, 5, 5] += 0.01  # a changed value: the content checksum no longer matches
    capsys.readouterr()
    assert cli.main(["train", "--data", str(root), "--out", str(tmp_path / "run2")]) == 2
    err = capsys.readouterr().err
    assert f"problem: {bad}: 'thickness': data differ from the content checksum" in err
    assert f"error: xsection train: {root}: the dataset fails validation" in err
    assert len(started) == 1  # nothing trained
    assert cli.main(["train", "--data", str(root), "--out", str(tmp_path / "run3"), "--no-validate"]) == 0
    assert len(started) == 2


# -- 6. sizes refused before anything is allocated, with the flag named -----------------------------------


@pytest.mark.parametrize("value", ["0", "-3"])
def test_batch_size_below_one_is_refused_naming_the_flag(tmp_path, capsys, value):
    from xsection_toolkit import cli

    root = sealed_toy_dataset(tmp_path / "ds")
    assert cli.main(["train", "--data", str(root), "--out", str(tmp_path / "run"), "--batch-size", value]) == 2
    err = capsys.readouterr().err
    assert f"error: train config: field 'batch_size' (--batch-size): must be an integer of at least 1, got {value}" \
        in err, err
    assert not (tmp_path / "run").exists()
    with pytest.raises(SystemExit) as exc:
        cli.main(["eval", "--checkpoint", str(tmp_path / "none.pt"), "--data", str(root), "--batch-size", value])
    assert exc.value.code == 2
    assert f"argument --batch-size: must be at least 1, got {value}" in capsys.readouterr().err


def test_tiny_voxels_are_refused_before_allocation(monkeypatch):
    from xsection_toolkit.fusion import volume
    from xsection_toolkit.fusion.grid import MAX_VOXELS, VoxelGrid

    with pytest.raises(ValueError, match=rf"^voxel_size \(--voxel-size\): 1e-06 m over these bounds gives .* more "
                                         rf"than {MAX_VOXELS}"):
        VoxelGrid.from_bounds((0, 0, 0), (0.5, 0.5, 0.5), 1e-6)
    with pytest.raises(ValueError, match=r"^voxel_size \(--voxel-size\): 1e-06 m"):
        volume.TSDFVolume((0, 0, 0), (0.5, 0.5, 0.5), 1e-6, 0.01, device="cpu")
    # Fewer voxels than the index bound, more bytes than the machine has: refused before the storage exists.
    monkeypatch.setattr(volume, "_physical_memory", lambda: 1 << 30)
    allocated = []
    monkeypatch.setattr(volume.TSDFVolume, "_alloc", lambda self: allocated.append(self))
    with pytest.raises(ValueError, match=r"^voxel_size \(--voxel-size\): 0.001 m gives \(500, 500, 500\) voxels, "
                                         r"1.4 GiB for the volume, more than this machine's 1.0 GiB of memory"):
        volume.TSDFVolume((0, 0, 0), (0.5, 0.5, 0.5), 0.001, 0.01, device="cpu")
    assert not allocated
    volume.TSDFVolume((0, 0, 0), (0.5, 0.5, 0.5), 0.005, 0.01, device="cpu")  # 12 MB: fine
    assert len(allocated) == 1


@pytest.mark.parametrize("keep", [0, 100, 0.5])
def test_a_truncated_frame_is_a_message_naming_it(tmp_path, keep):
    from xsection_toolkit.trainer.predict import load_frame

    path = tmp_path / "frame.npz"
    rng = np.random.default_rng(0)
    np.savez_compressed(path, depth=rng.random((48, 64), dtype=np.float32),
                        instance=(rng.random((48, 64)) > 0.5).astype(np.int32))
    assert load_frame(path)["depth"].shape == (48, 64)
    data = path.read_bytes()
    path.write_bytes(data[: int(keep * len(data)) if isinstance(keep, float) else keep])
    with pytest.raises(ValueError, match=rf"^{path}: not a readable frame \.npz \(truncated"):
        load_frame(path)


@pytest.mark.parametrize("suffix", ["npz", "h5"])
def test_a_truncated_volume_is_a_message_naming_it(tmp_path, suffix):
    from xsection_toolkit.fusion.volume import TSDFVolume

    path = tmp_path / f"volume.{suffix}"
    TSDFVolume((0, 0, 0), (0.1, 0.1, 0.1), 0.01, 0.03, device="cpu").save(path)
    assert TSDFVolume.load(path, device="cpu").grid.shape == (10, 10, 10)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=rf"^{path}: not a readable .* \(truncated"):
        TSDFVolume.load(path, device="cpu")


def test_an_enormous_scene_camera_is_refused_before_rendering(tmp_path):
    import json

    from xsection_toolkit.dataset_spec.config import MAX_IMAGE_PIXELS
    from xsection_toolkit.dataset_spec.scene import SceneError, load_scene

    mesh = write_obj(tmp_path / "cube.obj", box_corners((0, 0, 0)), CUBE_FACES)
    w, h = 400_000, 300_000
    scene = {"camera": {"K": [[w, 0, w / 2], [0, w, h / 2], [0, 0, 1]], "width": w, "height": h,
                        "world_from_camera": look_at(np.array([0.3, -0.3, 0.3]), np.zeros(3)).tolist()},
             "objects": [{"mesh": str(mesh), "world_from_object": np.eye(4).tolist()}]}
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(scene))
    with pytest.raises(SceneError, match=rf"^{path}: field 'camera': {w}x{h} exceeds {MAX_IMAGE_PIXELS} pixels"):
        load_scene(path)
    scene["camera"].update(K=[[60, 0, 32], [0, 60, 24], [0, 0, 1]], width=64, height=48)
    path.write_text(json.dumps(scene))
    assert load_scene(path).camera.width == 64


def test_a_truncated_shard_is_a_message_naming_it_when_the_trainer_reads_it(tmp_path, capsys):
    from xsection_toolkit import cli
    from xsection_toolkit.dataset_spec import shards as spec

    root = sealed_toy_dataset(tmp_path / "ds")
    victim = root / spec.SHARD_DIR / spec.shard_name(1)
    victim.write_bytes(victim.read_bytes()[:4096])
    from xsection_toolkit.trainer.data import ShardDataset

    with pytest.raises(spec.SpecError, match=rf"^{victim}: not a readable shard \(truncated or corrupt"):
        ShardDataset(root, split=None)  # what eval and train --no-validate read
    assert cli.main(["train", "--data", str(root), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert f"problem: {victim}: not a readable HDF5 file" in err, err


def test_overlaps_are_found_far_from_the_origin_and_a_far_solid_is_still_one():
    from xsection_toolkit.dataset_spec.meshes import find_overlaps

    verts, faces = two_boxes()
    far = np.array([120.0, -250.0, 40.0])  # metres: coordinates whose float32 rounding exceeds the probe offset
    found = find_overlaps(trimesh.Trimesh(verts + far, faces, process=False))
    assert found is not None and found.pairs == ((0, 1), (1, 0))
    assert find_overlaps(trimesh.Trimesh(box_corners(far), CUBE_FACES, process=False)) is None
