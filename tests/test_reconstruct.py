"""``xsection reconstruct``: the recording readers (TUM RGB-D, the toolkit's sequence) and the command's outputs.

TUM folders are written by ``tests/tum_fixture.py``, which shares no code with the reader. Small synthetic
recordings (an analytic sphere, ``fusion.synthetic``) cover the reader's rules and the bad inputs; one rendered
tabletop sequence in TUM layout checks the reconstruction against its ground truth.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from tum_fixture import sequence_to_tum, stem_of, write_masks, write_predictions, write_tum

from xsection_toolkit.dataset_spec import recordings as rec
from xsection_toolkit.experiments.reconstruct import ReconstructError, reconstruct
from xsection_toolkit.fusion.synthetic import Sphere, orbit_poses, render

K64 = np.array([[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]])
K64_ARG = "60,60,31.5,23.5"


def rz(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def sphere_recording(folder, n=5, rgb_offsets=None, gt=True, w_first=False):
    """N frames of a sphere (radius 0.1 m at the origin) on an orbit; ground truth at every 0.05 s; returns
    (stems, frames)."""
    poses = orbit_poses([0.0, 0.0, 0.0], 0.6, n * 4, elevation_deg=30.0)[:n]
    frames = [render(K64, 64, 48, T, spheres=[Sphere((0.0, 0.0, 0.0), 0.1)]) for T in poses]
    depth_times = 100.0 + 0.1 * np.arange(n)
    rgb_times = depth_times + (np.full(n, 0.004) if rgb_offsets is None else np.asarray(rgb_offsets))
    # Poses only at the frames' own times (interpolation hits them exactly), bracketing the first and last.
    gt_times = np.concatenate([[depth_times[0] - 0.05], depth_times, [depth_times[-1] + 0.05]])
    gt_poses = [poses[0], *poses, poses[-1]]
    stems = write_tum(folder, [f.depth for f in frames], [None] * n, depth_times, rgb_times, gt_times, gt_poses,
                      w_first=w_first, with_groundtruth=gt)
    return stems, frames


# --- reader rules -----------------------------------------------------------------------------------------------


def test_association_takes_the_nearest_within_tolerance_and_skips_the_rest(tmp_path):
    assert rec.associate([0.0, 1.0, 2.0], [0.01, 1.03, 1.99, 2.005], 0.02) == [(0, 0), (2, 3)]
    assert rec.associate([0.0, 0.001], [0.0005], 0.02) == [(0, 0)]  # a tie: the lower index
    # In a folder: frame 2's RGB is 30 ms away (over the 20 ms default) and is skipped and counted.
    stems, _ = sphere_recording(tmp_path / "tum", rgb_offsets=[0.004, -0.006, 0.03, 0.0, 0.019])
    r = rec.open_recording(tmp_path / "tum", "auto", K64)
    assert r.layout == "tum" and r.stems == [stems[i] for i in (0, 1, 3, 4)]
    assert [s["reason"] for s in r.skipped] == ["no_rgb"]
    assert len(rec.open_recording(tmp_path / "tum", "tum", K64, tolerance_s=0.05)) == 5
    # An extra colour image before the first depth image (rgb.txt line 3): pairing is by time, not by line.
    import shutil

    shutil.copy(tmp_path / "tum" / "rgb" / f"{stems[0]}.png", tmp_path / "tum" / "rgb" / "99.500000.png")
    lines = (tmp_path / "tum" / "rgb.txt").read_text().splitlines(keepends=True)
    (tmp_path / "tum" / "rgb.txt").write_text("".join(lines[:2] + ["99.500000 rgb/99.500000.png\n"] + lines[2:]))
    assert rec.open_recording(tmp_path / "tum", "tum", K64).stems == [stems[i] for i in (0, 1, 3, 4)]


def test_pose_interpolation_is_slerp_and_linear_and_never_extrapolates():
    T0, T1 = np.eye(4), np.eye(4)
    T1[:3, :3], T1[:3, 3] = rz(90), (1.0, 2.0, 3.0)
    mid, before, after = rec.interpolate_poses([0.0, 1.0], np.stack([T0, T1]), [0.5, -0.01, 1.01], max_gap_s=2.0)
    np.testing.assert_allclose(mid[:3, :3], rz(45), atol=1e-9)
    np.testing.assert_allclose(mid[:3, 3], (0.5, 1.0, 1.5))
    assert before is None and after is None
    quarter = rec.interpolate_poses([0.0, 1.0], np.stack([T0, T1]), [0.25], max_gap_s=2.0)[0]
    np.testing.assert_allclose(quarter[:3, :3], rz(22.5), atol=1e-9)  # slerp, not a normalised linear blend
    assert rec.interpolate_poses([0.0, 1.0], np.stack([T0, T1]), [0.5], max_gap_s=0.5) == [None]  # a gap


def test_quaternion_order_is_x_y_z_w(tmp_path):
    for w_first in (False, True):
        folder = tmp_path / ("wxyz" if w_first else "xyzw")
        depth = np.full((48, 64), 1.0, np.float32)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = rz(90), (0.1, 0.2, 0.3)
        write_tum(folder, [depth], [None], [5.0], [5.001], [4.95, 5.05], [T, T], w_first=w_first)
        pose = rec.open_recording(folder, "tum", K64).frame(0).world_from_camera
        np.testing.assert_allclose(pose[:3, 3], (0.1, 0.2, 0.3), atol=1e-6)
        assert np.allclose(pose[:3, :3], rz(90), atol=1e-6) != w_first
    assert (tmp_path / "xyzw" / "groundtruth.txt").read_text().splitlines()[-1].split()[4:] == \
        ["0.00000000", "0.00000000", "0.70710678", "0.70710678"]


def test_depth_png_is_5000_units_per_metre(tmp_path):
    depth = np.zeros((48, 64), np.float32)
    depth[10:20, 10:20] = 0.5
    depth[30:, :] = 2.3456
    write_tum(tmp_path, [depth], [None], [5.0], [5.0], [4.95, 5.05], [np.eye(4)] * 2)
    import cv2

    raw = cv2.imread(str(next((tmp_path / "depth").glob("*.png"))), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw[15, 15] == 2500
    f = rec.open_recording(tmp_path, "tum", K64).frame(0)
    assert f.depth_m.dtype == np.float32 and f.depth_m[15, 15] == pytest.approx(0.5)
    assert f.depth_m[40, 5] == pytest.approx(2.3456, abs=1e-4) and f.depth_m[0, 0] == 0
    assert f.rgb.shape == (48, 64, 3) and f.rgb.dtype == np.uint8 and f.labels is None


def test_intrinsics_by_name_numbers_and_file(tmp_path):
    np.testing.assert_allclose(rec.parse_intrinsics("fr1"), [[517.3, 0, 318.6], [0, 516.5, 255.3], [0, 0, 1]])
    np.testing.assert_allclose(rec.parse_intrinsics("fr3")[1], [0, 539.2, 247.6])
    np.testing.assert_allclose(rec.parse_intrinsics(K64_ARG), K64)
    (tmp_path / "k.txt").write_text("# fx fy cx cy\n60 60\n31.5 23.5\n")
    np.testing.assert_allclose(rec.parse_intrinsics(str(tmp_path / "k.txt")), K64)
    with pytest.raises(rec.RecordingError, match="fr4"):
        rec.parse_intrinsics("fr4")


# --- pairing by stem ------------------------------------------------------------------------------------------


def test_a_missing_mask_is_skipped_and_counted_and_strict_makes_it_an_error(tmp_path):
    stems, frames = sphere_recording(tmp_path / "tum")
    write_masks(tmp_path / "masks", stems[:2] + stems[3:], [f.instance for i, f in enumerate(frames) if i != 2], bits=8)
    out = tmp_path / "out"
    report = reconstruct(tmp_path / "tum", out, intrinsics=K64_ARG, masks=str(tmp_path / "masks"), no_thickness=True,
                         voxel_size=0.01, progress=False)
    assert report["frames"]["used"] == 4 and report["frames"]["skipped_by_reason"] == {"no_mask": 1}
    assert report["frames"]["skipped"][0]["stem"] == stems[2] and stems[2] not in report["frames"]["used_stems"]
    with pytest.raises(ReconstructError, match=rf"{stems[2]}\.png: missing"):
        reconstruct(tmp_path / "tum", tmp_path / "strict", intrinsics=K64_ARG, masks=str(tmp_path / "masks"),
                    no_thickness=True, voxel_size=0.01, strict=True, progress=False)
    assert not (tmp_path / "strict").exists() and not list(tmp_path.glob("strict.tmp-*"))  # nothing half-written


def test_predictions_are_paired_by_stem_never_by_position(tmp_path):
    stems, frames = sphere_recording(tmp_path / "tum")
    write_masks(tmp_path / "masks", stems, [f.instance for f in frames])
    # Each frame's prediction is a different constant, and frame 1's file is missing.
    preds = {s: np.where(f.instance > 0, 0.15 + 0.01 * i, 0).astype(np.float32) for i, (s, f) in enumerate(zip(stems, frames))}
    write_predictions(tmp_path / "pred", [s for s in stems if s != stems[1]], [preds[s] for s in stems if s != stems[1]])
    out = tmp_path / "out"
    report = reconstruct(tmp_path / "tum", out, intrinsics=K64_ARG, masks=str(tmp_path / "masks"),
                         predictions=tmp_path / "pred", voxel_size=0.01, progress=False)
    assert report["frames"]["skipped_by_reason"] == {"no_prediction": 1}
    assert report["frames"]["used_stems"] == [s for s in stems if s != stems[1]]
    for s in report["frames"]["used_stems"]:
        with np.load(out / "thickness" / f"{s}.npz") as z:
            np.testing.assert_array_equal(z["thickness"], preds[s])
            assert z["ids"].tolist() == [1]
    assert sorted(p.stem for p in (out / "thickness").glob("*.npz")) == sorted(report["frames"]["used_stems"])
    with np.load(out / "volume.npz") as z:
        assert z["tsdf"].shape == z["weight"].shape == z["occupancy"].shape and z["occupancy"].dtype == bool
        origin, vs = z["origin"], float(z["voxel_size"])
        assert vs == 0.01 and origin.shape == (3,)
        # The sphere's centre (world origin) lies in an occupied voxel: centres at origin + (index + 0.5) * vs.
        centre = np.floor((np.zeros(3) - origin) / vs).astype(int)
        assert z["occupancy"][tuple(centre)]
    assert {"mesh.ply", "volume.npz", "report.json", "preview.png", "thickness"} <= {p.name for p in out.iterdir()}
    assert set(json.loads((out / "report.json").read_text())["timings_s"]) >= {"fuse_s", "mesh_s"}


# --- bad input ---------------------------------------------------------------------------------------------------


def test_bad_inputs_give_clear_errors_naming_the_file_or_field(tmp_path, capsys):
    from xsection_toolkit.cli import main

    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("hello")
    assert main(["reconstruct", str(tmp_path / "junk"), "--out", str(tmp_path / "o1"), "--no-thickness"]) == 2
    err = capsys.readouterr().err
    assert "not a known recording layout" in err and "rgb.txt" in err and "Traceback" not in err

    stems, _ = sphere_recording(tmp_path / "tum")
    with pytest.raises(rec.RecordingError, match="does not store intrinsics.*--intrinsics"):
        rec.open_recording(tmp_path / "tum")
    assert main(["reconstruct", str(tmp_path / "tum"), "--out", str(tmp_path / "o2"), "--format", "bop",
                 "--no-thickness"]) == 2
    assert "scene_camera.json: missing (not a BOP scene" in capsys.readouterr().err
    with pytest.raises(ReconstructError, match="no instance labels.*--masks DIR"):
        reconstruct(tmp_path / "tum", tmp_path / "o3", intrinsics=K64_ARG, no_thickness=True, progress=False)

    empty = tmp_path / "empty"
    write_tum(empty, [], [], [], [], [1.0, 2.0], [np.eye(4)] * 2)
    with pytest.raises(rec.RecordingError, match=r"depth\.txt: no images listed \(empty recording\)"):
        rec.open_recording(empty, "auto", K64)

    sphere_recording(tmp_path / "late", rgb_offsets=np.full(5, 0.05))
    with pytest.raises(rec.RecordingError, match=r"depth\.txt: no depth timestamp has an rgb\.txt timestamp within 0\.02"):
        rec.open_recording(tmp_path / "late", "tum", K64)

    sphere_recording(tmp_path / "noposes", gt=False)
    with pytest.raises(rec.RecordingError, match=r"groundtruth\.txt: missing; reconstruction needs camera poses"):
        rec.open_recording(tmp_path / "noposes", "tum", K64)

    bad = tmp_path / "badgt"
    sphere_recording(bad)
    lines = (bad / "groundtruth.txt").read_text().splitlines()
    fields = lines[3].split()
    lines[3] = " ".join(fields[:6] + ["nan?"] + fields[7:])  # qz of the second pose
    (bad / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(rec.RecordingError, match=r"groundtruth\.txt:4: field 'qz' is not a number"):
        rec.open_recording(bad, "tum", K64)


def test_frames_outside_the_pose_range_are_skipped_and_counted(tmp_path):
    depth = np.full((48, 64), 1.0, np.float32)
    write_tum(tmp_path, [depth] * 3, [None] * 3, [1.0, 2.0, 3.0], [1.0, 2.0, 3.0], [1.5, 2.5], [np.eye(4)] * 2)
    r = rec.open_recording(tmp_path, "tum", K64, max_pose_gap_s=2.0)
    assert r.stems == [stem_of(2.0)] and [s["reason"] for s in r.skipped] == ["no_pose", "no_pose"]


# --- a rendered tabletop sequence in TUM layout -------------------------------------------------------------------


@pytest.fixture(scope="module")
def tabletop(renderer, tmp_path_factory):
    from xsection_toolkit.pipelines.tabletop import TabletopConfig, render_sequence

    root = tmp_path_factory.mktemp("tabletop")
    cfg = TabletopConfig(frames=12, width=320, height=240, render_rgb=False, arc_deg=150)
    seq = render_sequence(cfg, root / "seq", progress=False, renderer=renderer)
    return seq, sequence_to_tum(seq, root)


def _iou_against_truth(description, occupancy, origin, voxel_size):
    """IoU of a saved occupancy against the objects' solid voxelisation (as xsection fuse makes it) on a fixed
    grid of the same lattice around every object (8 cm margin), whatever the bounds the run fitted; and the
    objects' surfaces as one world-frame mesh."""
    import trimesh

    from xsection_toolkit.fusion import VoxelGrid, occupancy_metrics, voxelize_meshes

    meshes, poses = [], []
    for o in description["objects"]:
        m = trimesh.load(o["mesh"], force="mesh")
        m.merge_vertices(merge_tex=True, merge_norm=True)
        meshes.append(m)
        poses.append(np.array(o["world_from_object"]))
    world = trimesh.util.concatenate([m.copy().apply_transform(T) for m, T in zip(meshes, poses)])
    lo = np.floor((world.bounds[0] - 0.08 - origin) / voxel_size).astype(int)
    hi = np.ceil((world.bounds[1] + 0.08 - origin) / voxel_size).astype(int)
    grid = VoxelGrid(origin + lo * voxel_size, voxel_size, tuple(hi - lo))
    pred = np.zeros(grid.shape, bool)
    src = tuple(slice(max(a, 0), min(n, b)) for a, n, b in zip(lo, occupancy.shape, hi))  # volume index i ...
    dst = tuple(slice(s.start - a, s.stop - a) for s, a in zip(src, lo))  # ... is index i - lo here
    pred[dst] = occupancy[src]
    assert not occupancy.sum() - pred.sum(), "occupied voxels outside 8 cm of the objects"
    return occupancy_metrics(pred, voxelize_meshes(meshes, grid, poses)).iou, world


@pytest.mark.blender
def test_tabletop_in_tum_layout_thickness_doubles_df_iou_and_df_lies_on_the_surface(tabletop, tmp_path):
    import trimesh

    seq, fx = tabletop
    K = fx["K"]
    intr = f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}"
    r = rec.open_recording(fx["tum"], "auto", rec.parse_intrinsics(intr))
    assert r.stems == fx["stems"] and not r.skipped
    for i in (0, 5, 11):  # interpolated between samples of another rate: the rendered poses, to a fraction of a mm
        np.testing.assert_allclose(r.frame(i).world_from_camera, fx["poses"][i], atol=5e-4)
    common = dict(intrinsics=intr, masks=str(fx["masks"]), voxel_size=0.004, progress=False)
    ours = reconstruct(fx["tum"], tmp_path / "ours", predictions=fx["predictions"], **common)
    df = reconstruct(fx["tum"], tmp_path / "df", no_thickness=True, **common)
    ious = {}
    for name in ("ours", "df"):
        with np.load(tmp_path / name / "volume.npz") as z:
            ious[name], world = _iou_against_truth(fx["description"], z["occupancy"], z["origin"], float(z["voxel_size"]))
    mesh = trimesh.load(tmp_path / "df" / "mesh.ply", force="mesh")
    _, dist, _ = trimesh.proximity.closest_point(world, np.asarray(mesh.vertices)[::3])
    median = float(np.median(dist))
    print(f"IoU ours {ious['ours']:.3f} DF {ious['df']:.3f}; DF median surface distance {median * 1000:.2f} mm")
    assert ours["frames"]["used"] == df["frames"]["used"] == 12
    assert ious["ours"] >= 2 * ious["df"], ious
    assert median < 0.004, median


@pytest.mark.blender
def test_the_sequence_itself_reports_ground_truth_metrics(tabletop, tmp_path):
    seq, _ = tabletop
    report = reconstruct(seq, tmp_path / "out", masks="labels", no_thickness=True, frames=4, stride=3,
                         progress=False)
    assert report["layout"] == "sequence" and report["frames"]["used_stems"] == ["000000", "000003", "000006", "000009"]
    m = report["metrics"]
    # DF fits its bounds to what it saw; the truth is voxelised on a grid grown to hold the objects' backs too.
    assert 0 < m["iou"] < 1 and m["surface_distance_median_m"] < 0.004
    assert not m["objects_inside_grid"] and m["gt_grid_shape"] != report["settings"]["grid_shape"]


# --- thickness from a checkpoint ---------------------------------------------------------------------------------


@pytest.mark.torch
@pytest.mark.slow  # building two ResNet-18s (the test's and the loader's) takes over ten seconds on 2 shared cores
def test_checkpoint_predicts_thickness_files_and_the_report_says_so(tmp_path):
    from conftest import require

    torch = require("torch", "pip install -e '.[train]'")
    require("torchvision", "pip install -e '.[train]'")
    import dataclasses

    from bop_recording_fixture import write_bop_scene

    from xsection_toolkit.trainer import checkpoint as ckpt_io
    from xsection_toolkit.trainer.model import XSectionNet
    from xsection_toolkit.trainer.train import TrainConfig

    torch.manual_seed(0)
    model = XSectionNet("resnet18", "ds", pretrained=None)  # untrained: the test is the plumbing, not the accuracy
    last = [m for m in model.modules() if isinstance(m, torch.nn.Conv2d) and m.out_channels == 1][-1]
    with torch.no_grad():  # a constant positive output, so that a pasted prediction is visible
        last.weight.zero_()
        last.bias.fill_(0.5)
    config = TrainConfig(data=[str(tmp_path / "d")], backbone="resnet18", inputs="ds")
    ckpt = tmp_path / "tiny.pt"
    ckpt_io.save(ckpt, {"model": model.state_dict(), "model_config": model.config(),
                        "config": dataclasses.asdict(config), "crop_margin": 1.0})
    fx = write_bop_scene(tmp_path / "bop", n_views=2)
    out = tmp_path / "out"
    report = reconstruct(fx["scene"], out, checkpoint=ckpt, voxel_size=0.01, progress=False)
    assert report["thickness"] == f"checkpoint {ckpt}" and report["frames"]["used"] == 2
    assert sorted(p.stem for p in (out / "thickness").glob("*.npz")) == report["frames"]["used_stems"]
    for stem in report["frames"]["used_stems"]:
        with np.load(out / "thickness" / f"{stem}.npz") as z:
            mask = z["instance"] > 0
            assert z["ids"].tolist() == [1, 2] and z["thickness"].dtype == np.float32
            assert np.all(z["thickness"][~mask] == 0) and np.any(z["thickness"][mask] > 0)
    assert report["metrics"]["method"] == "thickness" and "iou" in report["metrics"]["df"]
