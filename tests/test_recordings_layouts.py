"""``xsection reconstruct`` on BOP scenes, YCB-Video videos and Voxlets scenes: each reader against its layout's
pitfalls (depth scale, millimetres, the world-to-camera inversion, mask naming, byte and axis order), ground-truth
metrics of DF and thickness fusion, and bad input.

Fixtures are written by ``tests/bop_recording_fixture.py``, ``tests/voxlets_fixture.py`` and the YCB-Video fixture
writer (``pipelines/ycbv_fixture.py``), none of which shares code with the readers.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from bop_recording_fixture import BOXES, write_bop_scene

from xsection_toolkit.dataset_spec import recordings as rec
from xsection_toolkit.dataset_spec.camera import backproject, transform_points
from xsection_toolkit.experiments.reconstruct import ReconstructError, _open_ycbv, reconstruct

VOXEL = 0.01


# --- BOP ---------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def bop_scene(tmp_path_factory):
    return write_bop_scene(tmp_path_factory.mktemp("bop"))


@pytest.mark.parametrize("depth_scale", [0.1, 1.0])
def test_bop_reader_depth_scale_millimetres_pose_inversion_and_mask_names(tmp_path, depth_scale):
    fx = write_bop_scene(tmp_path, n_views=2, depth_scale=depth_scale)
    for where in (fx["root"], fx["scene"]):  # a dataset root with one scene, or the scene folder
        r = rec.open_recording(where)
        assert r.layout == "bop" and r.stems == ["000000", "000001"] and r.has_labels
    for i in range(2):
        f = r.frame(i)
        truth = fx["frames"][i]
        # PNG * depth_scale = mm: within the PNG's rounding (half a unit).
        assert f.depth_m.dtype == np.float32
        np.testing.assert_allclose(f.depth_m, truth.depth, atol=depth_scale / 2000 + 1e-6)
        # cam_t_w2c in mm, and world_from_camera the inverse of [cam_R_w2c | cam_t_w2c].
        np.testing.assert_allclose(f.world_from_camera, fx["poses"][i], atol=1e-9)
        # mask_visib/<im:06d>_<k:06d>.png is gt entry k, instance k + 1.
        np.testing.assert_array_equal(f.labels, np.where(truth.instance <= len(BOXES), truth.instance, 0))
        np.testing.assert_allclose(f.K, [[75, 0, 39.5], [0, 75, 29.5], [0, 0, 1]])
    objects = r.ground_truth["objects"]
    assert [o["instance"] for o in objects] == [1, 2] and all(o["mesh_scale"] == 0.001 for o in objects)
    for o, box in zip(objects, fx["boxes"]):  # cam_t_m2c in mm, composed with the camera's world pose
        np.testing.assert_allclose(o["world_from_object"], box.world_from_box, atol=1e-9)


def test_reconstruct_bop_reports_ground_truth_metrics_of_df_and_thickness(bop_scene, tmp_path):
    fx = bop_scene
    ours = reconstruct(fx["root"], tmp_path / "ours", predictions=fx["predictions"], voxel_size=VOXEL, progress=False)
    st = ours["settings"]  # DF on the grid the thickness run fitted (its bounds hold the back surfaces too)
    df = reconstruct(fx["root"], tmp_path / "df", no_thickness=True, voxel_size=VOXEL, progress=False,
                     bounds=[*st["bounds_min_m"], *st["bounds_max_m"]])
    assert ours["layout"] == "bop" and ours["frames"]["used"] == 6 and not ours["frames"]["skipped"]
    m, d = ours["metrics"], df["metrics"]
    assert m["method"] == "thickness" and d["method"] == "df" and "df" not in d
    # The DF figures beside the thickness run are those of a DF run on the same frames and grid.
    for k in ("iou", "precision", "recall"):
        assert m["df"][k] == pytest.approx(d[k])
    assert m["iou"] > 1.4 * m["df"]["iou"] and m["recall"] > 0.9 > m["df"]["recall"], (m, d)
    # The models in mm are scaled to metres: the DF surface lies on them (a 1000x model would be metres away).
    assert d["surface_distance_median_m"] < VOXEL / 2
    saved = json.loads((tmp_path / "ours" / "report.json").read_text())
    assert saved["metrics"]["df"]["iou"] == pytest.approx(m["df"]["iou"])


def test_bop_missing_visible_mask_is_skipped_and_counted_or_an_error_with_strict(tmp_path):
    fx = write_bop_scene(tmp_path, n_views=3)
    (fx["scene"] / "mask_visib" / "000001_000001.png").unlink()
    report = reconstruct(fx["scene"], tmp_path / "out", no_thickness=True, voxel_size=VOXEL, progress=False)
    assert report["frames"]["used_stems"] == ["000000", "000002"]
    assert report["frames"]["skipped_by_reason"] == {"no_mask": 1}
    assert "mask_visib/000001_000001.png: missing" in report["frames"]["skipped"][0]["detail"]
    with pytest.raises(ReconstructError, match=r"mask_visib/000001_000001\.png: missing.*--strict"):
        reconstruct(fx["scene"], tmp_path / "strict", no_thickness=True, voxel_size=VOXEL, strict=True, progress=False)
    assert not (tmp_path / "strict").exists()


def test_bop_frames_without_a_world_pose_have_none_and_are_skipped_and_counted(tmp_path):
    fx = write_bop_scene(tmp_path, n_views=2, with_world_pose=False)
    r = rec.open_recording(fx["scene"])
    assert all(r.frame(i).world_from_camera is None for i in range(2)) and r.ground_truth is None
    with pytest.raises(ReconstructError, match=r"no frame left to fuse.*'no_pose': 2"):
        reconstruct(fx["scene"], tmp_path / "out", no_thickness=True, voxel_size=VOXEL, poses="recording",
                    progress=False)


def test_bop_bad_records_name_the_file_image_and_field(tmp_path):
    fx = write_bop_scene(tmp_path / "a", n_views=2)
    cam_path = fx["scene"] / "scene_camera.json"
    cams = json.loads(cam_path.read_text())

    def broken(edit):
        c = json.loads(json.dumps(cams))
        edit(c)
        cam_path.write_text(json.dumps(c))

    broken(lambda c: c["1"].pop("depth_scale"))
    with pytest.raises(rec.RecordingError, match=r"scene_camera\.json: image 1: field 'depth_scale' missing"):
        rec.open_recording(fx["scene"])
    broken(lambda c: c["0"].pop("cam_t_w2c"))
    with pytest.raises(rec.RecordingError, match=r"image 0: field 'cam_t_w2c' missing"):
        rec.open_recording(fx["scene"])
    broken(lambda c: c["0"].update(cam_K=[1, 2, 3]))
    with pytest.raises(rec.RecordingError, match=r"image 0: field 'cam_K': expected 9 finite numbers"):
        rec.open_recording(fx["scene"])
    cam_path.write_text("{}")
    with pytest.raises(rec.RecordingError, match=r"scene_camera\.json: no images \(empty recording\)"):
        rec.open_recording(fx["scene"])
    cam_path.write_text(json.dumps(cams))
    write_bop_scene(tmp_path / "a", n_views=1, scene_id=1)
    with pytest.raises(rec.RecordingError, match=r"a BOP root with 2 scenes .*pass one scene folder"):
        rec.open_recording(tmp_path / "a")


# --- YCB-Video -------------------------------------------------------------------------------------------------


def _coarse_raycast(meshes, cls, K, width, height, f=8):
    """The fixture's ray-cast at an eighth of the resolution, each sample repeated over 8x8 pixels (fast)."""
    from xsection_toolkit.pipelines.ycbv_fixture import raycast_depth

    Ks = np.array(K, np.float64)
    Ks[:2] /= f
    Ks[0, 2], Ks[1, 2] = (K[0, 2] + 0.5) / f - 0.5, (K[1, 2] + 0.5) / f - 0.5
    d, lab = raycast_depth(meshes, cls, Ks, width // f, height // f)
    return np.repeat(np.repeat(d, f, 0), f, 1), np.repeat(np.repeat(lab, f, 0), f, 1)


def test_ycbv_video_reads_in_the_fuse_world_frame_and_reports_metrics(tmp_path):
    import cv2

    from xsection_toolkit.pipelines.ycbv_fixture import write_fixture

    info = write_fixture(tmp_path, videos=(48,), frames_per_video=2, depth_fn=_coarse_raycast,
                         single_object_frame=None)
    r = rec.open_recording(tmp_path / "data" / "0048", readers={"ycbv": _open_ycbv})
    assert r.layout == "ycbv" and r.stems == ["000001-color", "000002-color"]
    assert rec.open_recording(tmp_path, readers={"ycbv": _open_ycbv}).stems == r.stems  # a root with one video
    for i in range(2):
        f = r.frame(i)
        # world_from_camera = inverse(rotation_translation_matrix), the frame xsection fuse --ycbv uses.
        np.testing.assert_allclose(f.world_from_camera, info["world_from_camera"][(48, i + 1)], atol=1e-9)
        raw = cv2.imread(str(tmp_path / "data" / "0048" / f"{i + 1:06d}-depth.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_allclose(f.depth_m, raw / info["factor_depth"], atol=1e-6)
        np.testing.assert_array_equal(f.labels, info["label"][(48, i + 1)])
    gt = r.ground_truth["objects"]
    assert [o["instance"] for o in gt] == info["objects"][(48, 1)]
    report = reconstruct(tmp_path / "data" / "0048", tmp_path / "out", no_thickness=True, voxel_size=VOXEL,
                         progress=False)
    m = report["metrics"]
    assert report["frames"]["used"] == 2 and 0 < m["iou"] < 1
    assert m["surface_distance_median_m"] < VOXEL / 2  # the fused surface lies on the posed models


# --- Voxlets -----------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def voxlets_scene(tmp_path_factory):
    from voxlets_fixture import write_scene

    root = tmp_path_factory.mktemp("voxlets")
    return write_scene(root / "scene_00", root / "pred")


def test_voxlets_reader_depth_scaling_pose_grid_frame_byte_and_axis_order(voxlets_scene):
    from voxlets_fixture import FLOOR
    from voxlets_fixture import VOXEL as VS

    fx = voxlets_scene
    r = rec.open_recording(fx["folder"])
    assert r.layout == "voxlets" and r.stems == fx["stems"] and r.has_labels
    vox = r.ground_truth["voxels"]
    # float16 little-endian, C order: the stored occupancy is the fixture's, voxel for voxel.
    np.testing.assert_array_equal(vox["occupied"], fx["sdf"] < 0)
    assert vox["voxel_size"] == VS and not vox["region"][:, :, :FLOOR].any() and vox["region"][:, :, FLOOR:].all()
    for i, truth in enumerate(fx["frames"]):
        f = r.frame(i)
        np.testing.assert_allclose(f.depth_m, truth.depth, atol=1e-4)  # value * depth_scaling / 65536
        objects = (truth.instance >= 1) & (truth.instance <= 2)
        assert np.array_equal(f.labels > 0, objects) and f.labels.max() == 2  # the two boxes, one component each
        # The masked depth, through pose (camera-to-world) and the grid's [R | T], lands on the true surface.
        pts = transform_points(f.world_from_camera, backproject(np.where(objects, f.depth_m, 0), f.K)
                               .reshape(-1, 3)[objects.reshape(-1)])
        idx = np.clip(np.floor(pts / VS).astype(int), 0, np.array(fx["sdf"].shape) - 1)
        assert np.median(np.abs(fx["sdf"][idx[:, 0], idx[:, 1], idx[:, 2]])) < VS


def test_voxlets_reconstruct_on_the_grid_reports_df_and_thickness(voxlets_scene, tmp_path):
    from voxlets_fixture import SHAPE
    from voxlets_fixture import VOXEL as VS

    fx = voxlets_scene
    bounds = [0, 0, 0, *(np.array(SHAPE) * VS)]
    report = reconstruct(fx["folder"], tmp_path / "out", predictions=fx["folder"].parent / "pred" / fx["folder"].name,
                         voxel_size=VS, bounds=bounds, progress=False)
    m = report["metrics"]
    assert m["same_lattice"] and m["gt_voxels_outside_grid"] == 0 and m["gt_region_voxels"] > 0
    assert m["iou"] > 2 * m["df"]["iou"] and m["recall"] > 0.9, m


def test_voxlets_bad_input_names_the_file_and_field(tmp_path):
    import shutil

    import yaml
    from voxlets_fixture import write_scene

    fx = write_scene(tmp_path / "s")
    scene = fx["folder"]
    pose_file = scene / "poses" / "000001.yaml"
    good = yaml.safe_load(pose_file.read_text())
    pose_file.write_text(yaml.safe_dump({k: v for k, v in good.items() if k != "depth_scaling"}))
    with pytest.raises(rec.RecordingError, match=r"000001\.yaml: field 'depth_scaling' missing"):
        rec.open_recording(scene)
    pose_file.write_text(yaml.safe_dump({**good, "image": "../../etc/passwd"}))
    with pytest.raises(rec.RecordingError, match=r"field 'image': '\.\./\.\./etc/passwd' points outside the scene"):
        rec.open_recording(scene)
    pose_file.write_text(yaml.safe_dump(good))
    # A frame whose foreground mask is missing is skipped and counted.
    (scene / "images" / "mask_00001.png").unlink()
    report = reconstruct(scene, tmp_path / "out", no_thickness=True, voxel_size=0.006, progress=False)
    assert report["frames"]["skipped_by_reason"] == {"no_mask": 1} and report["frames"]["used"] == 1
    meta = yaml.safe_load((scene / "tsdf_meta.yaml").read_text())
    (scene / "tsdf_meta.yaml").write_text(yaml.safe_dump({**meta, "shape": [4000, 4000, 4000]}))
    with pytest.raises(rec.RecordingError, match=r"tsdf_meta\.yaml: field 'shape' .* over the"):
        rec.open_recording(scene)
    (scene / "tsdf_meta.yaml").write_text(yaml.safe_dump({**meta, "shape": [10, 10, 10]}))
    with pytest.raises(rec.RecordingError, match=r"tsdf\.dat: \d+ bytes, but float16 over field 'shape'"):
        rec.open_recording(scene)
    (scene / "tsdf_meta.yaml").write_text(yaml.safe_dump({k: v for k, v in meta.items() if k != "voxelsize"}))
    with pytest.raises(rec.RecordingError, match=r"tsdf_meta\.yaml: field 'voxelsize' missing"):
        rec.open_recording(scene)
    shutil.rmtree(scene / "poses")
    (scene / "tsdf_meta.yaml").write_text(yaml.safe_dump(meta))
    with pytest.raises(rec.RecordingError, match=r"no frames \(empty recording\)"):
        rec.open_recording(scene)


def test_unknown_layout_and_wrong_format_are_clear_cli_errors(tmp_path, capsys):
    from xsection_toolkit.cli import main

    (tmp_path / "junk").mkdir()
    assert main(["reconstruct", str(tmp_path / "junk"), "--out", str(tmp_path / "o"), "--no-thickness"]) == 2
    err = capsys.readouterr().err
    assert "not a known recording layout" in err and "scene_camera.json" in err and "tsdf.dat" in err
    assert "Traceback" not in err
    assert main(["reconstruct", str(tmp_path / "junk"), "--out", str(tmp_path / "o"), "--format", "voxlets",
                 "--no-thickness"]) == 2
    assert "tsdf_meta.yaml: missing" in capsys.readouterr().err
