"""Background sources: NYU Depth v2 .mat (real layout), image-pair folders, procedural rooms."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import trimesh

from xsection_toolkit.dataset_spec.camera import NYU_K, backproject, transform_points
from xsection_toolkit.pipelines.backgrounds import (
    Background,
    BackgroundError,
    BackgroundSource,
    FolderBackgrounds,
    NYUBackgrounds,
)
from xsection_toolkit.pipelines.rooms import FLOOR, ProceduralBackgrounds
from xsection_toolkit.pipelines.sources import load_background_source

H, W = 480, 640


# --------------------------------------------------------------------------------------------- NYU


def _frame(i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame ``i`` as MATLAB holds it, (H, W[, 3]): a pattern with no symmetry a wrong transpose could keep."""
    y, x = np.mgrid[0:H, 0:W]
    rgb = np.stack([(x + 2 * y + 7 * i) % 256, (3 * x + y) % 256, (x * y + 50 * i) % 256], axis=-1).astype(np.uint8)
    depth = (1.0 + 0.002 * x + 0.003 * y + 0.5 * i).astype(np.float32)
    raw = depth.copy()
    raw[(x // 40 + y // 30 + i) % 5 == 0] = 0  # holes, like rawDepths
    return rgb, depth, raw


def _write_nyu(path: Path, n: int = 3, **override) -> None:
    """A labeled-NYU-like file in the real on-disk layout: MATLAB v7.3 (HDF5 with a 512-byte user block),
    every axis reversed, so ``images`` is (N, 3, W, H) and ``depths`` (N, W, H)."""
    frames = [_frame(i) for i in range(n)]
    data = {
        "images": np.stack([f[0].transpose(2, 1, 0) for f in frames]),
        "depths": np.stack([f[1].T for f in frames]),
        "rawDepths": np.stack([f[2].T for f in frames]),
        "labels": np.zeros((n, W, H), np.uint16),
    }
    data.update(override)
    with h5py.File(path, "w", userblock_size=512) as f:
        for k, v in data.items():
            if v is not None:
                f.create_dataset(k, data=v, chunks=(1, *v.shape[1:]) if v.ndim > 1 else None)
    with open(path, "r+b") as f:  # MATLAB's text header lives in the user block
        f.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2012 HDF5 schema 1.00 .")


@pytest.fixture(scope="module")
def nyu_mat(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("nyu") / "nyu_depth_v2_labeled.mat"
    _write_nyu(path)
    return path


def test_nyu_reads_frames_in_image_axes(nyu_mat):
    src = NYUBackgrounds(nyu_mat)
    assert isinstance(src, BackgroundSource)
    assert len(src) == 3 and (src.width, src.height) == (W, H)
    for i in (0, 2, 1):
        rgb, depth, _ = _frame(i)
        bg = src.get(i)
        assert bg.rgb.shape == (H, W, 3) and bg.rgb.dtype == np.uint8 and bg.rgb.flags.c_contiguous
        assert bg.depth_m.shape == (H, W) and bg.depth_m.dtype == np.float32
        np.testing.assert_array_equal(bg.rgb, rgb)
        np.testing.assert_array_equal(bg.depth_m, depth)
        np.testing.assert_array_equal(bg.K, np.array(NYU_K))
        assert bg.id == f"nyu/{i:04d}"


def test_nyu_raw_depths_keep_holes(nyu_mat):
    raw = NYUBackgrounds(nyu_mat, depth_key="rawDepths").get(1)
    np.testing.assert_array_equal(raw.depth_m, _frame(1)[2])
    assert (raw.depth_m == 0).mean() > 0.1
    with pytest.raises(BackgroundError, match=r"depth_key"):
        NYUBackgrounds(nyu_mat, depth_key="depth")


def test_nyu_survives_pickling_and_bounds(nyu_mat):
    src = NYUBackgrounds(nyu_mat)
    src.get(0)  # opens the handle; a worker process must reopen its own
    clone = pickle.loads(pickle.dumps(src))
    np.testing.assert_array_equal(clone.get(2).rgb, _frame(2)[0])
    with pytest.raises(IndexError):
        src.get(3)
    src.close()


def test_nyu_errors_name_file_and_field(tmp_path):
    missing = tmp_path / "missing.mat"
    _write_nyu(missing, images=None)
    with pytest.raises(BackgroundError, match=rf"{missing}: field 'images' missing"):
        NYUBackgrounds(missing)
    raw_missing = tmp_path / "no_raw.mat"
    _write_nyu(raw_missing, rawDepths=None)
    NYUBackgrounds(raw_missing)  # depths alone is fine
    with pytest.raises(BackgroundError, match=rf"{raw_missing}: field 'rawDepths' missing"):
        NYUBackgrounds(raw_missing, depth_key="rawDepths")

    # Written in image axes instead of MATLAB's reversed ones.
    not_reversed = tmp_path / "not_reversed.mat"
    _write_nyu(not_reversed, images=np.zeros((3, H, W, 3), np.uint8))
    with pytest.raises(BackgroundError, match=rf"{not_reversed}: field 'images' must be \(N, 3, W, H\)"):
        NYUBackgrounds(not_reversed)
    wrong_depth = tmp_path / "wrong_depth.mat"
    _write_nyu(wrong_depth, depths=np.zeros((3, H, W), np.float32))
    with pytest.raises(BackgroundError, match=rf"{wrong_depth}: field 'depths' must be \(3, 640, 480\)"):
        NYUBackgrounds(wrong_depth)
    int_depth = tmp_path / "int_depth.mat"
    _write_nyu(int_depth, depths=np.zeros((3, W, H), np.uint16))
    with pytest.raises(BackgroundError, match=rf"{int_depth}: field 'depths'.*uint16"):
        NYUBackgrounds(int_depth)
    small = tmp_path / "small.mat"
    _write_nyu(small, images=np.zeros((3, 3, 64, 48), np.uint8), depths=np.ones((3, 64, 48), np.float32),
               rawDepths=None, labels=None)
    with pytest.raises(BackgroundError, match=rf"{small}: frames are 64x48.*pass K"):
        NYUBackgrounds(small)
    K = np.array([[50.0, 0, 31.5], [0, 50, 23.5], [0, 0, 1]])
    assert NYUBackgrounds(small, K=K).get(0).rgb.shape == (48, 64, 3)


def test_nyu_corrupt_and_absent_files(tmp_path, nyu_mat):
    with pytest.raises(BackgroundError, match=rf"{tmp_path / 'nope.mat'}: NYU .mat file does not exist"):
        NYUBackgrounds(tmp_path / "nope.mat")
    v5 = tmp_path / "v5.mat"
    v5.write_bytes(b"MATLAB 5.0 MAT-file" + bytes(200))
    with pytest.raises(BackgroundError, match=rf"{v5}: not an HDF5 file"):
        NYUBackgrounds(v5)
    truncated = tmp_path / "truncated.mat"
    truncated.write_bytes(nyu_mat.read_bytes()[: 3 * 1024 * 1024])
    with pytest.raises(BackgroundError, match=rf"{truncated}: cannot open as HDF5"):
        NYUBackgrounds(truncated).get(2)


# ------------------------------------------------------------------------------------------ folder


def _pair(h: int, w: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    depth_mm = rng.integers(0, 6000, (h, w), dtype=np.uint16)
    return rgb, depth_mm


def test_folder_round_trip_both_layouts(tmp_path):
    root = tmp_path / "frames"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_a, d_a = _pair(30, 40, 1)
    cv2.imwrite(str(root / "000001-color.png"), cv2.cvtColor(rgb_a, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(root / "000001-depth.png"), d_a)
    rgb_b, d_b = _pair(30, 40, 2)
    cv2.imwrite(str(root / "rgb" / "kitchen.png"), cv2.cvtColor(rgb_b, cv2.COLOR_RGB2BGR))
    depth_b = d_b.astype(np.float32) / 1000
    depth_b[0, 0] = np.nan  # NaN and negatives are missing
    depth_b[0, 1] = -1
    np.save(root / "depth" / "kitchen.npy", depth_b)
    K = [[40.0, 0, 19.5], [0, 40.0, 14.5], [0, 0, 1]]
    np.savetxt(root / "K.txt", K)
    src = FolderBackgrounds(root)
    assert isinstance(src, BackgroundSource) and len(src) == 2
    a, b = src.get(0), src.get(1)
    assert (a.id, b.id) == ("000001", "kitchen")
    np.testing.assert_array_equal(a.rgb, rgb_a)
    np.testing.assert_allclose(a.depth_m, d_a / 1000.0, rtol=1e-6)
    np.testing.assert_array_equal(b.rgb, rgb_b)
    assert b.depth_m[0, 0] == 0 and b.depth_m[0, 1] == 0
    np.testing.assert_array_equal(b.depth_m[1:], depth_b[1:])
    np.testing.assert_array_equal(a.K, np.array(K))
    # depth_scale: YCB-Video style 1/10000 m units.
    np.testing.assert_allclose(FolderBackgrounds(root, depth_scale=10000).get(0).depth_m, d_a / 10000.0, rtol=1e-6)
    # intrinsics.json wins over K.txt; an explicit K wins over both.
    (root / "intrinsics.json").write_text(json.dumps({"fx": 41.0, "fy": 42.0, "cx": 19.0, "cy": 14.0}))
    assert FolderBackgrounds(root).get(0).K[1, 1] == 42.0
    assert FolderBackgrounds(root, K=np.diag([50.0, 50.0, 1.0]) + [[0, 0, 20], [0, 0, 15], [0, 0, 0]]).K[0, 0] == 50


def test_folder_errors_name_the_file(tmp_path):
    with pytest.raises(BackgroundError, match="does not exist"):
        FolderBackgrounds(tmp_path / "missing")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(BackgroundError, match=rf"{empty}: no RGB-D pairs found"):
        FolderBackgrounds(empty)

    root = tmp_path / "f"
    root.mkdir()
    rgb, d = _pair(20, 30, 3)
    cv2.imwrite(str(root / "a-color.png"), rgb)
    with pytest.raises(BackgroundError, match=rf"{root / 'a-color.png'}: colour image without a depth"):
        FolderBackgrounds(root, K=np.eye(3))
    cv2.imwrite(str(root / "a-depth.png"), d[:10])
    with pytest.raises(BackgroundError, match=rf"{root}: no intrinsics"):
        FolderBackgrounds(root)
    np.savetxt(root / "K.txt", [[1.0, 2.0], [3.0, 4.0]])
    with pytest.raises(BackgroundError, match=rf"{root / 'K.txt'}: expected 3 rows"):
        FolderBackgrounds(root)
    (root / "K.txt").write_text("30 0 14.5\n0 30 9.5\n0 0 1\n")
    src = FolderBackgrounds(root)
    with pytest.raises(BackgroundError, match=rf"{root / 'a-depth.png'}: depth is 30x10 but a-color.png is 30x20"):
        src.get(0)
    cv2.imwrite(str(root / "a-depth.png"), (d[:20] // 64).astype(np.uint8))
    with pytest.raises(BackgroundError, match=rf"{root / 'a-depth.png'}: depth PNG must be single-channel uint16"):
        src.get(0)
    (root / "a-color.png").write_bytes(b"\x89PNG garbage")
    with pytest.raises(BackgroundError, match=rf"{root / 'a-color.png'}: cannot read colour image"):
        src.get(0)
    with pytest.raises(BackgroundError, match=r"depth_scale"):
        FolderBackgrounds(root, depth_scale=0)


# -------------------------------------------------------------------------------------- procedural


@pytest.fixture(scope="module")
def small_rooms():
    return ProceduralBackgrounds(6, width=160, height=120, seed=3, holes=False)


def test_procedural_shapes_and_determinism():
    a, b = ProceduralBackgrounds(4, seed=7), ProceduralBackgrounds(4, seed=7)
    assert isinstance(a, BackgroundSource) and len(a) == 4
    f0, g0 = a.get(2), b.get(2)
    assert isinstance(f0, Background)
    assert f0.rgb.shape == (480, 640, 3) and f0.rgb.dtype == np.uint8
    assert f0.depth_m.shape == (480, 640) and f0.depth_m.dtype == np.float32
    np.testing.assert_array_equal(f0.K, np.array(NYU_K))
    np.testing.assert_array_equal(f0.rgb, g0.rgb)
    np.testing.assert_array_equal(f0.depth_m, g0.depth_m)
    assert f0.id == "procedural/7/000002"
    other = a.get(1)
    assert not np.array_equal(other.depth_m, f0.depth_m)
    assert not np.array_equal(ProceduralBackgrounds(4, seed=8).get(2).rgb, f0.rgb)
    assert f0.rgb.reshape(-1, 3).std(axis=0).min() > 10, "textured, not flat"
    with pytest.raises(IndexError):
        a.get(4)


def test_a_procedural_window_is_the_whole_frames_pixels():
    """``get(i, window)`` makes only the window, each pixel exactly the whole frame's: the ray-cast, the shading,
    the row-block sensor noise and every kind of depth hole (projector shadows from far to the right, edges,
    dropout, blobs), at windows anywhere, on the frame's edges too."""
    src = ProceduralBackgrounds(4, seed=5, holes=True)
    rng = np.random.default_rng(11)
    for i in range(4):
        full = src.get(i)
        shadows = (full.depth_m == 0).sum()
        assert shadows > 1000
        windows = [(0, 0, 640, 480), (0, 0, 1, 1), (639, 479, 640, 480), (600, 0, 640, 37)]
        # Windows that end just inside the widest runs of missing depth: a projector shadow there comes from an
        # edge far to the window's right.
        holes = np.pad(full.depth_m == 0, ((0, 0), (1, 1)))
        starts = np.argwhere(holes[:, 1:-1] & ~holes[:, :-2])
        ends = np.argwhere(holes[:, 1:-1] & ~holes[:, 2:])
        widest = np.argsort(ends[:, 1] - starts[:, 1])[-8:]
        assert (ends[widest, 1] - starts[widest, 1]).max() > 20
        windows += [(max(0, x - 4), max(0, y - 2), x + 2, min(480, y + 3)) for y, x in starts[widest]]
        for _ in range(10):
            x0, y0 = int(rng.integers(0, 620)), int(rng.integers(0, 460))
            windows.append((x0, y0, int(min(640, x0 + rng.integers(1, 260))), int(min(480, y0 + rng.integers(1, 200)))))
        for x0, y0, x1, y1 in windows:
            got = src.get(i, (x0, y0, x1, y1))
            where = f"frame {i}, window {(x0, y0, x1, y1)}"
            np.testing.assert_array_equal(got.rgb[y0:y1, x0:x1], full.rgb[y0:y1, x0:x1], err_msg=where)
            np.testing.assert_array_equal(got.depth_m[y0:y1, x0:x1], full.depth_m[y0:y1, x0:x1], err_msg=where)
            outside = np.ones((480, 640), bool)
            outside[y0:y1, x0:x1] = False
            assert not got.rgb[outside].any() and not got.depth_m[outside].any(), where
    with pytest.raises(BackgroundError, match=r"window \[10, 10, 700, 20\] is not inside the 640x480 frame"):
        src.get(0, (10, 10, 700, 20))


def test_procedural_depth_range_and_holes():
    clean, holey = ProceduralBackgrounds(3, seed=1, holes=False), ProceduralBackgrounds(3, seed=1, holes=True)
    for i in range(3):
        c, h = clean.get(i), holey.get(i)
        assert (c.depth_m > 0).all(), "no holes when disabled"
        assert 0.3 < c.depth_m.min() and c.depth_m.max() < 8.5
        assert 1.0 < np.median(c.depth_m) < 4.0
        missing = h.depth_m == 0
        assert 0.003 < missing.mean() < 0.4
        np.testing.assert_array_equal(h.depth_m[~missing], c.depth_m[~missing])  # holes only remove
        np.testing.assert_array_equal(h.rgb, c.rgb)
        valid = h.depth_m[~missing]
        assert valid.min() >= 0.5 and valid.max() <= 5.0


def test_procedural_floor_depth_is_analytic(small_rooms):
    for i in range(3):
        out = small_rooms.render(i)
        scene, K = out["scene"], small_rooms.K
        T = scene.world_from_camera
        assert T[2, 1] < 0, "image down must point down in the world"
        v, u = np.nonzero(out["surface"] == FLOOR)
        assert len(u) > 100
        ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], axis=1)
        d_world = ray @ T[:3, :3].T
        z_floor = -T[2, 3] / d_world[:, 2]  # planar depth where the pixel ray meets z = 0
        np.testing.assert_allclose(out["depth_m"][v, u], z_floor, rtol=2e-6)
        # Every back-projected point lies inside the room.
        p = transform_points(T, backproject(out["depth_m"], K).reshape(-1, 3))
        assert (p > -1e-4).all() and (p < scene.room_hi + 1e-4).all()


def test_procedural_depth_matches_mesh_ray_cast(small_rooms):
    """Independent check: the same scene as triangle meshes, ray-cast by trimesh."""
    out = small_rooms.render(4)
    scene, K, T = out["scene"], small_rooms.K, out["scene"].world_from_camera
    room = trimesh.creation.box(bounds=[[0, 0, 0], scene.room_hi])
    meshes = [room] + [trimesh.creation.box(bounds=b) for b in scene.boxes]
    world = trimesh.util.concatenate(meshes)
    rng = np.random.default_rng(0)
    v, u = rng.integers(0, 120, 300), rng.integers(0, 160, 300)
    ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(300)], axis=1)
    d = ray @ T[:3, :3].T
    locs, idx, _ = world.ray.intersects_location(np.tile(T[:3, 3], (300, 1)), d, multiple_hits=True)
    t = np.linalg.norm(locs - T[:3, 3], axis=1) / np.linalg.norm(d[idx], axis=1)  # planar depth per hit
    first = np.full(300, np.inf)
    np.minimum.at(first, idx, t)
    assert np.isfinite(first).all()
    np.testing.assert_allclose(out["depth_m"][v, u], first, atol=1e-4)


def test_procedural_other_sizes():
    src = ProceduralBackgrounds(2, width=320, height=240)
    bg = src.get(0)
    assert bg.rgb.shape == (240, 320, 3) and bg.depth_m.shape == (240, 320)
    # NYU_K rescaled by 1/2 with pixel centres kept on integers: cx' = (cx + 0.5) / 2 - 0.5.
    assert bg.K[0, 0] == pytest.approx(NYU_K[0][0] / 2) and bg.K[0, 2] == pytest.approx((NYU_K[0][2] + 0.5) / 2 - 0.5)
    full = ProceduralBackgrounds(2).get(0)
    # Same scene: the half-size frame's centre pixel sees the same depth as the matching full-size pixels.
    assert bg.depth_m[120, 160] == pytest.approx(full.depth_m[240:242, 320:322].mean(), rel=0.05)
    K = np.array([[200.0, 0, 99.5], [0, 200.0, 74.5], [0, 0, 1]])
    assert ProceduralBackgrounds(1, width=200, height=150, K=K).get(0).K[0, 0] == 200.0
    for bad in ({"count": 0}, {"count": 1, "seed": -1}, {"count": 1, "width": 4}):
        with pytest.raises(BackgroundError):
            ProceduralBackgrounds(**bad)


# --------------------------------------------------------------------------------------- dispatch


def test_load_background_source(tmp_path, nyu_mat):
    src = load_background_source({"type": "procedural", "count": 5, "width": 64, "height": 48, "holes": False})
    assert isinstance(src, ProceduralBackgrounds) and len(src) == 5 and src.get(0).rgb.shape == (48, 64, 3)
    assert len(load_background_source("procedural")) == 1000
    nyu = load_background_source({"type": "nyu", "path": str(nyu_mat), "depth_key": "rawDepths"})
    assert isinstance(nyu, NYUBackgrounds) and nyu.depth_key == "rawDepths"
    assert isinstance(load_background_source(str(nyu_mat)), NYUBackgrounds)
    root = tmp_path / "f"
    root.mkdir()
    cv2.imwrite(str(root / "x-color.png"), np.zeros((4, 4, 3), np.uint8))
    cv2.imwrite(str(root / "x-depth.png"), np.ones((4, 4), np.uint16))
    folder = load_background_source({"type": "folder", "root": str(root), "K": np.eye(3).tolist(), "depth_scale": 1})
    assert folder.get(0).depth_m[0, 0] == 1.0
    with pytest.raises(BackgroundError, match=r"backgrounds\.type"):
        load_background_source({"type": "sunrgbd"})
    with pytest.raises(BackgroundError, match=r"backgrounds\.path"):
        load_background_source({"type": "nyu"})
    with pytest.raises(BackgroundError, match=r"unknown field.*'mat'"):
        load_background_source({"type": "nyu", "mat": "x.mat"})


# ------------------------------------------------------------------------------- prefetch in a dataset


def _small_dataset(tmp_path, background):
    from xsection_toolkit.dataset_spec.config import load_config
    from xsection_toolkit.pipelines.synthetic import SyntheticDataset

    return SyntheticDataset(load_config(None, {"objects": {"type": "embedded", "names": ["bowl"]},
                                               "views_per_object": 4, "background": background,
                                               "image": {"width": 160, "height": 120, "intrinsics": "nyu"}}))


def test_a_prefetched_background_is_the_one_fitted_in_place(tmp_path):
    """The helper thread fits exactly what :meth:`BackgroundFeed.get` would, and only once."""
    ds = _small_dataset(tmp_path, {"type": "procedural", "count": 4})
    direct = [ds.feed._fit(i) for i in range(4)]
    ds.feed.prefetch(2)
    ds.feed.prefetch(2)  # already pending: not fitted twice
    assert list(ds.feed._pending) == [2]
    got = ds.feed.get(2)
    assert not ds.feed._pending and 2 in ds.feed._fitted
    for a, b in zip(got, direct[2]):
        np.testing.assert_array_equal(a, b)
    ds.feed.prefetch(2)  # fitted already: nothing to do
    assert not ds.feed._pending
    for i in (0, 1, 3):  # at most two wait at a time; the oldest unasked one is dropped
        ds.feed.prefetch(i)
    assert list(ds.feed._pending) == [1, 3]
    np.testing.assert_array_equal(ds.feed.get(0)[0], direct[0][0])  # dropped: fitted when asked for


def test_a_failed_prefetch_raises_where_the_background_is_asked_for(tmp_path):
    folder = tmp_path / "bg"
    folder.mkdir()
    for i in range(2):
        cv2.imwrite(str(folder / f"{i:06d}-color.png"), np.zeros((120, 160, 3), np.uint8))
        cv2.imwrite(str(folder / f"{i:06d}-depth.png"), np.full((120, 160), 1000, np.uint16))
    np.savetxt(folder / "K.txt", [[130.0, 0, 79.5], [0, 130.0, 59.5], [0, 0, 1]])
    ds = _small_dataset(tmp_path, {"type": "folder", "root": str(folder)})
    (folder / "000001-color.png").write_bytes(b"not a png")
    ds.feed.prefetch(1)
    ds.feed.wait()  # waits without raising: the error belongs to whoever asks for the background
    with pytest.raises(BackgroundError, match="000001-color.png"):
        ds.feed.get(1)
