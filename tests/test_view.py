"""Inspection: units on every HDF5 dataset, `xsection view` PNGs with colour bars, the contact sheet's bars,
and the make targets, on a small dataset rendered with real Blender (those tests are marked ``blender`` by their
``renderer`` fixture); the views of analytic shards and of a BOP scene written here by hand need no Blender."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest

from xsection_toolkit.dataset_spec import preview
from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.dataset_spec.config import load_config
from xsection_toolkit.pipelines import synthetic, view
from xsection_toolkit.pipelines.dataset_preview import write_preview

REPO = Path(__file__).resolve().parents[1]
TILE_W, TILE_H = 128 * view.ZOOM, 96 * view.ZOOM
BAR = 64


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, renderer):
    import yaml

    root = tmp_path_factory.mktemp("view")
    cfg = root / "c.yaml"
    cfg.write_text(yaml.safe_dump({"objects": {"type": "embedded", "names": ["sugar_box"]}, "views_per_object": 3,
                                   "samples_per_shard": 2, "image": {"width": 320, "height": 240},
                                   "render": {"samples": 2, "denoise": False},
                                   "background": {"type": "procedural", "count": 2}}))
    synthetic.run(load_config(cfg), root / "data", progress=False, renderer=renderer)
    return root / "data"


def read_png(path: Path) -> np.ndarray:
    img = cv2.imread(str(path))
    assert img is not None, path
    return img[..., ::-1]


def test_every_dataset_carries_units_and_a_description(dataset):
    with h5py.File(spec.shard_paths(dataset)[0]) as h5:
        for f in spec.FIELDS:
            assert h5[f.name].attrs["units"] == (f.unit or "1"), f.name
            assert h5[f.name].attrs["description"] == f.doc and "\n" not in f.doc, f.name
        assert h5["depth"].attrs["units"] == "m" and h5["thickness"].attrs["units"] == "m"
        assert h5["object_id"].attrs["units"] == "1"


def test_view_writes_one_png_per_sample_with_every_image_field_and_colour_bars(dataset, tmp_path):
    r = subprocess.run([sys.executable, "-m", "xsection_toolkit.cli", "view", str(dataset), "--index", "0", "2",
                        "--save", str(tmp_path)], capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in tmp_path.glob("*.png")) == ["shard-00000_0000.png", "shard-00001_0000.png"]
    img = read_png(tmp_path / "shard-00001_0000.png")
    # Header, then rgb | depth + bar | mask | thickness + bar, 2 px gaps.
    assert img.shape == (18 + TILE_H, 4 * TILE_W + 2 * BAR + 3 * 2, 3), img.shape
    with h5py.File(dataset / "shards" / "shard-00001.h5") as h5:
        rgb, thickness = h5["rgb"][0], h5["thickness"][0]
    body = img[18:]
    big = cv2.resize(rgb, None, fx=view.ZOOM, fy=view.ZOOM, interpolation=cv2.INTER_NEAREST)
    np.testing.assert_array_equal(body[20:, :TILE_W], big[20:])  # below the tile's title
    t0 = 3 * TILE_W + BAR + 3 * 2  # thickness tile's left edge
    thick = body[20:, t0:t0 + TILE_W]
    covered = cv2.resize((thickness > 0).astype(np.uint8), None, fx=view.ZOOM, fy=view.ZOOM,
                         interpolation=cv2.INTER_NEAREST)[20:]
    assert (thick[covered == 0] == 0).all() and (thick[covered > 0].max(axis=1) > 0).all()
    # The bar beside it runs the colour map from the top (max) to the bottom (0 mm).
    bar = body[:, t0 + TILE_W:t0 + TILE_W + 12]
    top, bottom = preview.colorize(np.array([[1.0]]), 0.0, 1.0)[0, 0], preview.colorize(np.array([[1e-9]]), 0.0, 1.0)[0, 0]
    assert np.abs(bar[1, 5].astype(int) - top).max() <= 8 and np.abs(bar[-2, 5].astype(int) - bottom).max() <= 8


def test_view_of_one_shard_with_chosen_keys_and_an_extra_field(dataset, tmp_path):
    shard = tmp_path / "data" / "shards" / "shard-00000.h5"
    shard.parent.mkdir(parents=True)
    shutil.copy(spec.shard_paths(dataset)[0], shard)
    with h5py.File(shard, "a") as h5:
        ds = h5.create_dataset("normal_z", data=np.random.default_rng(0).random((2, 96, 128)).astype(np.float32))
        ds.attrs["units"] = "1"
    (written,) = view.write_views(shard, [1], keys=["depth"])
    assert written == tmp_path / "data" / "previews" / "view" / "shard-00000_0001.png"
    assert read_png(written).shape == (18 + TILE_H, TILE_W + BAR, 3)
    with h5py.File(shard) as h5:
        assert view.image_keys(h5) == ["rgb", "depth", "mask", "thickness", "normal_z"]
    paths = view.write_views(shard, save=tmp_path / "all")
    assert len(paths) == 2 and read_png(paths[0]).shape[1] == 5 * TILE_W + 3 * BAR + 4 * 2


def test_view_errors_name_the_file_and_the_field(dataset, tmp_path):
    shard = spec.shard_paths(dataset)[0]
    with pytest.raises(spec.SpecError, match=r"shard-00000.h5: no field 'normals'"):
        view.write_views(shard, [0], keys=["normals"], save=tmp_path)
    with pytest.raises(ValueError, match=r"--index 7: .* has samples 0..2"):
        view.write_views(dataset, [7], save=tmp_path)
    r = subprocess.run([sys.executable, "-m", "xsection_toolkit.cli", "view", str(tmp_path / "nothing.h5")],
                       capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 2 and "nothing.h5: no such shard" in r.stderr


def test_contact_sheet_has_colour_bars_and_ranges(dataset, tmp_path):
    sheet = read_png(write_preview(dataset, count=3, out_dir=tmp_path)[0])
    assert sheet.shape[1] == 4 * 256 + 2 * BAR + 3 * 2
    depth_bar = sheet[:192, 256 + 2 + 256:256 + 2 + 256 + 12]
    top = preview.colorize(np.array([[1.0]]), 0.0, 1.0)[0, 0]
    assert np.abs(depth_bar[1, 5].astype(int) - top).max() <= 8


@pytest.fixture(scope="module")
def occluded(tmp_path_factory) -> Path:
    """A real shard folder of analytic crops with an occluder: amodal masks, occluded fractions, 3 layers."""
    from xsection_toolkit.trainer.toydata import write_toy_dataset

    return write_toy_dataset(tmp_path_factory.mktemp("occluded") / "ds", num_shards=1, per_shard=3, val_every=0,
                             occluder=True, layers=3)


def test_view_shows_the_amodal_mask_and_every_layer(occluded, tmp_path):
    with h5py.File(spec.shard_paths(occluded)[0]) as h5:
        assert view.image_keys(h5) == ["rgb", "depth", "mask", "thickness", "amodal_mask", "layers"]
        row = int(np.argmax(h5["occluded_fraction"][()]))
        mask, amodal, layers = h5["mask"][row], h5["amodal_mask"][row], h5["layers"][row]
    (path,) = view.write_views(occluded, [row], save=tmp_path)
    img = read_png(path)
    # rgb | depth + bar | mask | thickness + bar | amodal | layer 0 | layer 1 | layer 2 + one bar
    assert img.shape == (18 + TILE_H, 8 * TILE_W + 3 * BAR + 7 * 2, 3), img.shape
    body = img[18:]
    a0 = 4 * TILE_W + 2 * BAR + 4 * 2
    tile = body[20:, a0:a0 + TILE_W]
    hidden = cv2.resize(((amodal > 0) & (mask == 0)).astype(np.uint8), None, fx=view.ZOOM, fy=view.ZOOM,
                        interpolation=cv2.INTER_NEAREST)[20:] > 0
    assert hidden.any() and (tile[hidden] == preview.OCCLUDED_RGB).all() and not (tile[~hidden] == preview.OCCLUDED_RGB).all(axis=-1).any()
    # Layer 1 (behind the occluder: the target) is drawn where it exists and black elsewhere.
    l1 = body[20:, a0 + 2 * (TILE_W + 2):a0 + 2 * (TILE_W + 2) + TILE_W]
    has = cv2.resize((layers[1, 1] > 0).astype(np.uint8), None, fx=view.ZOOM, fy=view.ZOOM,
                     interpolation=cv2.INTER_NEAREST)[20:] > 0
    assert has.any() and (l1[~has] == 0).all() and (l1[has].max(axis=-1) > 0).all()


def test_contact_sheet_shows_the_amodal_mask_and_the_second_layer(occluded, tmp_path):
    sheet = read_png(write_preview(occluded, count=3, out_dir=tmp_path)[0])
    assert sheet.shape[1] == 6 * 256 + 3 * BAR + 5 * 2
    assert (sheet == preview.OCCLUDED_RGB).all(axis=-1).any()


def test_make_validate_and_preview_targets(dataset, tmp_path):
    data = tmp_path / "d"
    shutil.copytree(dataset, data)
    r = subprocess.run(["make", "-s", "validate", f"DATASET={data}"], cwd=REPO, capture_output=True, text=True,
                       timeout=300, check=False)
    assert r.returncode == 0 and "OK: 2 shards, 3 samples" in r.stdout, r.stdout + r.stderr
    r = subprocess.run(["make", "-s", "preview", f"OUT={tmp_path}", "DATASET=" + str(data)], cwd=REPO,
                       capture_output=True, text=True, timeout=300, check=False)
    assert r.returncode == 0, r.stdout + r.stderr
    assert (data / "previews" / "contact_sheet.png").exists() and len(list((data / "previews" / "view").glob("*.png"))) == 3  # --count 4 of 3 samples
    # OUT alone names the dataset folder as `make dataset` does: OUT/dataset.
    r = subprocess.run(["make", "-s", "validate", f"OUT={tmp_path / 'nowhere'}"], cwd=REPO, capture_output=True,
                       text=True, timeout=120, check=False)
    assert r.returncode != 0 and str(tmp_path / "nowhere" / "dataset") in r.stdout + r.stderr


# -- BOP frames ---------------------------------------------------------------------------------------------------
BOP_W, BOP_H = 64, 48


@pytest.fixture(scope="module")
def bop_scene(tmp_path_factory) -> Path:
    """A BOP scene folder written with json and OpenCV alone: image 5, two objects, object 1 partly behind 0."""
    import json

    folder = tmp_path_factory.mktemp("bop") / "train_pbr" / "000002"
    for d in ("rgb", "depth", "mask", "mask_visib", "thickness", "back_depth"):
        (folder / d).mkdir(parents=True)
    cam = {"cam_K": [60.0, 0, 31.5, 0, 60.0, 23.5, 0, 0, 1], "depth_scale": 0.1, "thickness_scale": 0.05,
           "back_depth_scale": 0.05}
    (folder / "scene_camera.json").write_text(json.dumps({"5": cam}))
    eye = [1, 0, 0, 0, 1, 0, 0, 0, 1]
    (folder / "scene_gt.json").write_text(json.dumps({"5": [{"cam_R_m2c": eye, "cam_t_m2c": [0, 0, 500], "obj_id": 3},
                                                            {"cam_R_m2c": eye, "cam_t_m2c": [9, 0, 700], "obj_id": 1}]}))
    amodal = np.zeros((2, BOP_H, BOP_W), bool)
    amodal[0, 22:40, 10:34] = True
    amodal[1, 24:44, 26:56] = True
    visible = amodal.copy()
    visible[1] &= ~amodal[0]  # object 0 in front
    depth = np.zeros((BOP_H, BOP_W), np.uint16)
    depth[visible[1]], depth[visible[0]] = 7000, 5000
    thickness = np.where(visible.any(axis=0), 600, 0).astype(np.uint16)  # 30 mm
    cv2.imwrite(str(folder / "rgb" / "000005.png"), np.full((BOP_H, BOP_W, 3), 90, np.uint8))
    cv2.imwrite(str(folder / "depth" / "000005.png"), depth)
    cv2.imwrite(str(folder / "thickness" / "000005.png"), thickness)
    cv2.imwrite(str(folder / "back_depth" / "000005.png"), (depth * 2 + thickness).astype(np.uint16))
    for k in range(2):
        cv2.imwrite(str(folder / "mask" / f"000005_{k:06d}.png"), amodal[k].astype(np.uint8) * 255)
        cv2.imwrite(str(folder / "mask_visib" / f"000005_{k:06d}.png"), visible[k].astype(np.uint8) * 255)
    return folder


def test_view_of_a_bop_frame_shows_each_visible_mask_in_its_instance_colour(bop_scene, tmp_path):
    r = subprocess.run([sys.executable, "-m", "xsection_toolkit.cli", "view", str(bop_scene), "--index", "0",
                        "--save", str(tmp_path)], capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 0, r.stderr
    assert [p.name for p in tmp_path.glob("*.png")] == ["000002_000005.png"]
    img = read_png(tmp_path / "000002_000005.png")
    # Header, then rgb | depth + bar | masks | thickness + bar, 2 px gaps, at the frame's own size.
    assert img.shape == (18 + BOP_H, 4 * BOP_W + 2 * BAR + 3 * 2, 3), img.shape
    m0 = 2 * BOP_W + BAR + 2 * 2
    tile = img[18:, m0:m0 + BOP_W]
    visible = np.stack([cv2.imread(str(bop_scene / "mask_visib" / f"000005_{k:06d}.png"), 0) > 0 for k in range(2)])
    amodal = np.stack([cv2.imread(str(bop_scene / "mask" / f"000005_{k:06d}.png"), 0) > 0 for k in range(2)])
    outlines = []
    for a in amodal:  # the pixels of each amodal mask with a 4-neighbour outside it
        out = np.pad(~a, 1, constant_values=True)
        outlines.append(a & (out[:-2, 1:-1] | out[2:, 1:-1] | out[1:-1, :-2] | out[1:-1, 2:]))
    inside = ~np.any(outlines, axis=0)
    inside[:16] = False  # under the tile's title
    for k in range(2):
        assert (visible[k] & inside).sum() > 100
        assert (tile[visible[k] & inside] == view.instance_color(k)).all(), k
    assert (tile[~visible.any(axis=0) & inside] == 0).all()
    # The hidden part of object 1's amodal mask shows as its outline, over object 0's visible pixels.
    hidden_edge = outlines[1] & visible[0]
    hidden_edge[:16] = False
    assert hidden_edge.any()
    lighter = (view.instance_color(1).astype(int) + 255) // 2
    assert (tile[hidden_edge] == lighter).all()


def test_view_of_a_bop_frame_names_a_bad_index_and_key(bop_scene, tmp_path):
    with pytest.raises(ValueError, match=r"--index 1: .*000002 has images 0..0"):
        view.write_views(bop_scene, [1], save=tmp_path)
    with pytest.raises(ValueError, match="--keys normals: a BOP frame shows rgb, depth, masks"):
        view.write_views(bop_scene, [0], keys=["normals"], save=tmp_path)
    (path,) = view.write_views(bop_scene, keys=["back_depth"])  # the default folder: DIR/previews/view
    assert path == bop_scene.parents[1] / "previews" / "view" / "000002_000005.png"
    assert read_png(path).shape == (18 + BOP_H, BOP_W + BAR, 3)
