"""The YCB-Video reader against a fixture written in exactly the real layout (xsection_toolkit.pipelines.ycbv_fixture).

One ray-cast fixture (two videos, both cameras, a single-object frame and a wrong-pose frame) is written
once per module; layout, split and error tests use a fast stub depth_fn instead.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import scipy.io

from xsection_toolkit.dataset_spec.camera import YCBV_K_0000_0059, YCBV_K_0060_ON, project, projected_box
from xsection_toolkit.pipelines.ycbv import (
    VALIDATION_VIDEOS,
    YCBV_CLASSES,
    YCBVideo,
    YCBVideoError,
    even_spread,
    is_validation_video,
)
from xsection_toolkit.pipelines.ycbv_fixture import FACTOR_DEPTH, raycast_depth, write_fixture

WRONG = (1, 2)
QUANT_M = 0.5 / FACTOR_DEPTH + 1e-6  # rounding to uint16 at 10000 units/m, plus float32 slack


@pytest.fixture(scope="module")
def fixture(tmp_path_factory):
    root = tmp_path_factory.mktemp("ycbv")
    report = write_fixture(root, wrong_pose_frames={WRONG: {"translation_m": (0.03, 0.0, 0.0)}})
    return YCBVideo(root), report


def splat_depth(meshes, class_indexes, K, width, height):
    """Fast stand-in depth_fn: fills each mesh's projected box with its nearest vertex z (z-buffered)."""
    depth = np.zeros((height, width), np.float32)
    label = np.zeros((height, width), np.uint8)
    for mesh, c in zip(meshes, class_indexes):
        box = projected_box(K, mesh.vertices, width, height)
        if box is None:
            continue
        x0, y0, x1, y1 = box
        z = np.float32(mesh.vertices[:, 2].min())
        d, lab = depth[y0:y1, x0:x1], label[y0:y1, x0:x1]
        nearer = (d == 0) | (z < d)
        d[nearer], lab[nearer] = z, c
    return depth, label


@pytest.fixture(scope="module")
def stub_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("ycbv_stub")
    report = write_fixture(root, videos=(1, 48, 60), frames_per_video=5, depth_fn=splat_depth)
    return root, report


@pytest.fixture
def stub_copy(stub_root, tmp_path):
    """A private copy of the stub dataset that a test may damage."""
    dst = tmp_path / "ycbv"
    shutil.copytree(stub_root[0], dst)
    return dst


def _rewrite_meta(path, **changes):
    meta = {k: v for k, v in scipy.io.loadmat(str(path)).items() if not k.startswith("__")}
    meta.update(changes)
    scipy.io.savemat(str(path), meta, format="5", do_compression=True)


# ----------------------------------------------------------------------------------------------- layout


def test_layout_and_listing(fixture):
    ds, report = fixture
    assert ds.sequences() == [1, 60]
    for seq in (1, 60):
        assert ds.frames(seq) == [1, 2, 3]
        for f in (1, 2, 3):
            for suffix in ("color.png", "depth.png", "label.png", "meta.mat", "box.txt"):
                assert ds.frame_path(seq, f, suffix).is_file()
    lines = (ds.root / "classes.txt").read_text().splitlines()
    assert lines == list(YCBV_CLASSES) and len(lines) == 21
    for name in report["models"]:
        assert ds.model_path(name) == ds.root / "models" / name / "textured.obj"
        assert ds.load_model(name).is_watertight


def test_frame_arrays_shapes_and_dtypes(fixture):
    ds, _ = fixture
    fr = ds.read_frame(1, 1, with_vertmap=True)
    assert fr.rgb.shape == (480, 640, 3) and fr.rgb.dtype == np.uint8
    assert fr.depth_m.shape == (480, 640) and fr.depth_m.dtype == np.float32
    assert fr.label.shape == (480, 640) and fr.label.dtype == np.uint8
    assert fr.K.shape == (3, 3) and fr.K.dtype == np.float64
    assert fr.vertmap.shape == (480, 640, 3) and fr.vertmap.dtype == np.float32
    assert fr.factor_depth == FACTOR_DEPTH
    assert ds.read_frame(1, 1).vertmap is None
    # Channel order: the chef can is blue in the fixture, so RGB (not BGR) has blue > red on it.
    can = fr.label == ds.class_index("002_master_chef_can")
    assert fr.rgb[can][:, 2].mean() > fr.rgb[can][:, 0].mean() + 50


def test_raw_meta_has_real_shapes_and_dtypes(fixture):
    ds, _ = fixture
    meta = scipy.io.loadmat(str(ds.frame_path(1, 1, "meta.mat")))
    assert meta["cls_indexes"].shape == (3, 1) and meta["cls_indexes"].dtype == np.uint8
    assert meta["factor_depth"].shape == (1, 1) and meta["factor_depth"][0, 0] == 10000
    assert meta["intrinsic_matrix"].shape == (3, 3) and meta["intrinsic_matrix"].dtype == np.float64
    assert meta["poses"].shape == (3, 4, 3) and meta["poses"].dtype == np.float64
    assert meta["center"].shape == (3, 2)
    assert meta["rotation_translation_matrix"].shape == (3, 4)
    assert meta["vertmap"].shape == (480, 640, 3) and meta["vertmap"].dtype == np.float32


# ----------------------------------------------------------------------------------------------- content


def test_intrinsics_come_from_each_meta_file(fixture, stub_copy):
    ds, _ = fixture
    for f in (1, 2, 3):
        np.testing.assert_array_equal(ds.read_frame(1, f).K, np.array(YCBV_K_0000_0059))
        np.testing.assert_array_equal(ds.read_frame(60, f).K, np.array(YCBV_K_0060_ON))
    # The meta's own matrix wins over the per-video constant.
    K = np.array(YCBV_K_0000_0059)
    K[0, 2] += 7.0
    _rewrite_meta(YCBVideo(stub_copy).frame_path(1, 2, "meta.mat"), intrinsic_matrix=K)
    np.testing.assert_array_equal(YCBVideo(stub_copy).read_frame(1, 2).K, K)


def test_depth_matches_depth_fn_within_quantisation(fixture):
    ds, report = fixture
    for key, want in report["depth_m"].items():
        fr = ds.read_frame(*key)
        hit = want > 0
        assert hit.sum() > 1000
        assert np.abs(fr.depth_m[hit] - want[hit]).max() <= QUANT_M
        if key != WRONG:  # labels follow the annotated pose, so only the wrong-pose frame differs
            np.testing.assert_array_equal(fr.label, report["label"][key])
        # Off the objects the depth is the table top (or missing), never nearer than the objects' range.
        assert np.all((fr.depth_m[~hit] == 0) | (fr.depth_m[~hit] > 0.5))


def test_depth_recomputed_from_read_poses_and_models(fixture):
    """End to end: read models and poses, ray-cast, and land on the stored depth; the wrong pose does not."""
    ds, _ = fixture

    def rendered(fr):
        meshes = [ds.load_model(o.class_name).apply_transform(o.camera_from_object) for o in fr.objects]
        return raycast_depth(meshes, [o.class_index for o in fr.objects], fr.K, 640, 480)

    fr = ds.read_frame(60, 1)
    depth, label = rendered(fr)
    hit = depth > 0
    assert np.abs(fr.depth_m[hit] - depth[hit]).max() <= QUANT_M
    np.testing.assert_array_equal(label, fr.label)

    # A 3 cm shift of the chef can: much of its rendered silhouette sees the table behind it in the depth.
    fr = ds.read_frame(*WRONG)
    depth, label = rendered(fr)
    on = label == fr.objects[0].class_index
    assert np.mean(np.abs(fr.depth_m[on] - depth[on]) > 0.01) > 0.2


def test_single_object_frame_loads_2d_poses(fixture):
    ds, report = fixture
    assert report["single_object_frames"] == [(60, 3)]
    raw = scipy.io.loadmat(str(ds.frame_path(60, 3, "meta.mat")))
    assert raw["poses"].shape == (3, 4)
    assert raw["cls_indexes"].shape == (1, 1)
    fr = ds.read_frame(60, 3)
    assert len(fr.objects) == 1
    np.testing.assert_allclose(fr.objects[0].camera_from_object, report["camera_from_object"][(60, 3)][0], atol=1e-12)
    assert set(np.unique(fr.label)) == {0, fr.objects[0].class_index}


def test_class_names_are_one_based(fixture):
    ds, report = fixture
    assert ds.classes == list(YCBV_CLASSES)
    assert ds.class_name(1) == "002_master_chef_can" and ds.class_name(21) == "061_foam_brick"
    assert ds.class_index("003_cracker_box") == 2
    fr = ds.read_frame(1, 1)
    assert [o.class_index for o in fr.objects] == report["objects"][(1, 1)]
    for o in fr.objects:
        assert o.class_name == ds.classes[o.class_index - 1]
        assert (fr.label == o.class_index).sum() > 500
    assert set(np.unique(fr.label)) <= {0, *(o.class_index for o in fr.objects)}
    for bad in (0, 22):
        with pytest.raises(YCBVideoError, match="unknown class index"):
            ds.class_name(bad)


def test_center_is_projected_model_origin_and_box_covers_label(fixture):
    ds, _ = fixture
    for seq in ds.sequences():
        for f in ds.frames(seq):
            fr = ds.read_frame(seq, f)
            for o in fr.objects:
                uv = project(fr.K, o.camera_from_object[None, :3, 3])[0]
                np.testing.assert_allclose(o.center, uv, atol=1e-9)
                vs, us = np.nonzero(fr.label == o.class_index)
                x1, y1, x2, y2 = o.box
                assert x1 - 1 <= us.min() and us.max() <= x2 + 1 and y1 - 1 <= vs.min() and vs.max() <= y2 + 1


def test_poses_are_the_written_truth_and_the_scene_is_static(fixture):
    ds, report = fixture
    for seq in ds.sequences():
        world = []
        for f in ds.frames(seq):
            fr = ds.read_frame(seq, f)
            np.testing.assert_allclose(fr.world_from_camera, report["world_from_camera"][(seq, f)], atol=1e-12)
            for i, o in enumerate(fr.objects):
                want = report["camera_from_object"][(seq, f)][i]
                if (seq, f) == WRONG and i == report["wrong_pose_frames"][WRONG]["object"]:
                    want = report["wrong_pose_frames"][WRONG]["written"]
                np.testing.assert_allclose(o.camera_from_object, want, atol=1e-12)
            if (seq, f) != WRONG:
                world.append(fr.world_from_object(0))
        # The camera moves, the objects do not: world_from_object is the same in every frame.
        for T in world[1:]:
            np.testing.assert_allclose(T, world[0], atol=1e-9)
    for T in report["world_from_camera"].values():
        assert T[2, 1] < -0.5  # upright camera: image-down is world-down (z up), as YCB-Video was filmed
    cams = [report["world_from_camera"][(1, f)][:3, 3] for f in (1, 2, 3)]
    steps = [np.linalg.norm(b - a) for a, b in zip(cams, cams[1:])]
    assert all(0.01 < s < 0.15 for s in steps)  # smooth motion between consecutive frames


def test_wrong_pose_frame_is_recorded(fixture):
    _, report = fixture
    w = report["wrong_pose_frames"][WRONG]
    np.testing.assert_allclose(w["written"][:3, 3] - w["true"][:3, 3], [0.03, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(w["written"][:3, :3], w["true"][:3, :3], atol=1e-12)


def test_vertmap_lies_on_the_model_surface(fixture):
    ds, _ = fixture
    fr = ds.read_frame(1, 1, with_vertmap=True)
    rng = np.random.default_rng(0)
    for o in fr.objects:
        pts = fr.vertmap[fr.label == o.class_index]
        pts = pts[rng.choice(len(pts), 100, replace=False)]
        _, dist, _ = ds.load_model(o.class_name).nearest.on_surface(pts)
        assert dist.max() < 1e-4


# ----------------------------------------------------------------------------------------------- splits


def test_image_sets_and_split_by_video(stub_root):
    root, report = stub_root
    ds = YCBVideo(root)
    assert ds.image_set("train") == [(1, f) for f in range(1, 6)] + [(60, f) for f in range(1, 6)]
    assert ds.image_set("val") == [(48, f) for f in range(1, 6)]
    assert ds.image_set("keyframe") == [(48, 1), (48, 3), (48, 5)]
    assert set(ds.image_set("keyframe")) <= set(ds.image_set("val"))
    assert report["image_sets"]["val"] == ds.image_set("val")
    assert ds.train_sequences() == [1, 60] and ds.validation_sequences() == [48]
    assert VALIDATION_VIDEOS == tuple(range(48, 60))
    assert [is_validation_video(s) for s in (0, 47, 48, 59, 60, 91)] == [False, False, True, True, False, False]
    np.testing.assert_array_equal(ds.read_frame(48, 1).K, np.array(YCBV_K_0000_0059))


def test_select_frames_even_spread(stub_root):
    ds = YCBVideo(stub_root[0])
    assert ds.select_frames(1, 3) == [1, 3, 5]
    assert ds.select_frames(1, 2) == [1, 5]
    assert ds.select_frames(1, 100) == [1, 2, 3, 4, 5]  # the paper's 100 per video, capped by the video
    assert ds.select_frames(48, 2, mode="image_set", image_set="keyframe") == [1, 5]
    assert ds.select_frames(1, 5, mode="image_set", image_set="val") == []
    assert even_spread(list(range(1, 101)), 4) == [1, 34, 67, 100]
    assert even_spread([1, 2, 3], 1) == [2] and even_spread([1, 2], 0) == []
    with pytest.raises(ValueError, match="mode"):
        ds.select_frames(1, 2, mode="random")
    with pytest.raises(ValueError, match="image_set"):
        ds.select_frames(1, 2, mode="image_set")


@pytest.mark.slow  # writes the fixture a second time (3.5 s): make test only
def test_fixture_is_deterministic(stub_root, tmp_path):
    again = write_fixture(tmp_path, videos=(1, 48, 60), frames_per_video=5, depth_fn=splat_depth)
    for key, T in stub_root[1]["camera_from_object"].items():
        np.testing.assert_array_equal(again["camera_from_object"][key], T)


# ----------------------------------------------------------------------------------------------- errors


def test_missing_model_names_the_file(stub_copy):
    (stub_copy / "models" / "003_cracker_box" / "textured.obj").unlink()
    ds = YCBVideo(stub_copy)
    with pytest.raises(YCBVideoError, match=r"003_cracker_box/textured\.obj: missing model"):
        ds.model_path("003_cracker_box")
    with pytest.raises(YCBVideoError, match="unknown class name"):
        ds.model_path("999_nothing")


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("poses", np.zeros((4, 4, 3)), r"field 'poses': expected shape \(3, 4, N\) or \(3, 4\), got \(4, 4, 3\)"),
        ("poses", np.zeros((3, 4, 2)), r"'cls_indexes' has 3 entries but field 'poses' has 2"),
        ("intrinsic_matrix", np.eye(3, 4), r"field 'intrinsic_matrix': expected shape \(3, 3\)"),
        ("cls_indexes", np.array([[1], [2]], np.uint8), r"'cls_indexes' has 2 entries but field 'poses' has 3"),
        ("cls_indexes", np.array([[1], [2], [30]], np.uint8), r"field 'cls_indexes': unknown class index \[30\]"),
        ("center", np.zeros((3, 3)), r"field 'center': expected shape \(3, 2\)"),
        ("rotation_translation_matrix", np.eye(4), r"field 'rotation_translation_matrix': expected shape \(3, 4\)"),
    ],
)
def test_bad_meta_field_names_file_and_field(stub_copy, field, value, message):
    ds = YCBVideo(stub_copy)
    path = ds.frame_path(1, 2, "meta.mat")
    _rewrite_meta(path, **{field: value})
    with pytest.raises(YCBVideoError, match=message) as e:
        ds.read_frame(1, 2)
    assert str(path) in str(e.value)


def test_missing_meta_field_names_it(stub_copy):
    ds = YCBVideo(stub_copy)
    path = ds.frame_path(1, 2, "meta.mat")
    meta = {k: v for k, v in scipy.io.loadmat(str(path)).items() if not k.startswith("__") and k != "center"}
    scipy.io.savemat(str(path), meta)
    with pytest.raises(YCBVideoError, match=f"{path}: field 'center' is missing"):
        ds.read_frame(1, 2)


def test_depth_png_of_wrong_size_or_dtype(stub_copy):
    import cv2

    ds = YCBVideo(stub_copy)
    path = ds.frame_path(60, 1, "depth.png")
    cv2.imwrite(str(path), np.zeros((240, 320), np.uint16))
    with pytest.raises(YCBVideoError, match=f"{path}: depth image must be 640x480, got 320x240"):
        ds.read_frame(60, 1)
    cv2.imwrite(str(path), np.zeros((480, 640), np.uint8))
    with pytest.raises(YCBVideoError, match=f"{path}: depth image must be single-channel uint16"):
        ds.read_frame(60, 1)


def test_label_png_of_wrong_size(stub_copy):
    import cv2

    ds = YCBVideo(stub_copy)
    path = ds.frame_path(60, 1, "label.png")
    cv2.imwrite(str(path), np.zeros((480, 641), np.uint8))
    with pytest.raises(YCBVideoError, match=f"{path}: label image must be 640x480"):
        ds.read_frame(60, 1)


@pytest.mark.parametrize("suffix", ["color.png", "depth.png", "label.png", "meta.mat"])
def test_missing_frame_file_names_it(stub_copy, suffix):
    ds = YCBVideo(stub_copy)
    path = ds.frame_path(48, 3, suffix)
    path.unlink()
    with pytest.raises(YCBVideoError, match=f"{path}: missing"):
        ds.read_frame(48, 3)


def test_missing_box_file_gives_no_boxes(stub_copy):
    ds = YCBVideo(stub_copy)
    ds.frame_path(48, 3, "box.txt").unlink()
    assert all(o.box is None for o in ds.read_frame(48, 3).objects)


def test_malformed_text_files_name_file_and_line(stub_copy):
    ds = YCBVideo(stub_copy)
    (stub_copy / "image_sets" / "val.txt").write_text("0048/000001\n48-2\n")
    with pytest.raises(YCBVideoError, match=r"val\.txt:2: expected a line like '0048/000001'"):
        ds.image_set("val")
    ds.frame_path(1, 1, "box.txt").write_text("002_master_chef_can 1 2 3\n")
    with pytest.raises(YCBVideoError, match=r"000001-box\.txt:1: expected '<class_name> x1 y1 x2 y2'"):
        ds.read_frame(1, 1)
    with pytest.raises(YCBVideoError, match=r"missing image set"):
        ds.image_set("test")
    (stub_copy / "classes.txt").unlink()
    with pytest.raises(YCBVideoError, match=r"classes\.txt: missing class list"):
        YCBVideo(stub_copy)
