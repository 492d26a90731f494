"""BOP scenes (``xsection scenes``, ``pipelines/scenes.py``; layout ``dataset_spec/bop.py``): one tiny real render
of a 2-scene dataset, shared by every test, against the layout's invariants; the reader on a scene written by
hand."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from xsection_toolkit.dataset_spec import bop

SPLIT = "train_pbr"


@pytest.fixture(scope="module")
def dataset(renderer, tmp_path_factory):
    """(job, out folder, engine report) of 2 scenes x 2 views at 160x120, 4 spp, one scene per chunk, with 2 layers."""
    from xsection_toolkit.pipelines import scenes

    config = scenes.load_scenes_config(Path(__file__).parents[1] / "configs" / "scenes.yaml", {
        "image": {"width": 160, "height": 120}, "render": {"samples": 4, "layers": 2},
        "background": {"type": "procedural", "count": 2, "holes": False},
        "scenes": {"num_scenes": 2, "views_per_scene": 2, "scenes_per_chunk": 1, "split": SPLIT}})
    out = tmp_path_factory.mktemp("bop")
    report = scenes.run(config, out, progress=False, renderer=renderer)
    return scenes.ScenesJob(config, out), out, report


@pytest.fixture(scope="module")
def rerender(dataset, renderer):
    """The render result of scene 1, image 1, rendered again from its plan."""
    job, _, _ = dataset
    return renderer.render(job.scene(job.scene_plan(1), 1)).full_frame()


def _images(out: Path):
    for folder in sorted((out / SPLIT).iterdir()):
        for im in bop.read_scene(folder):
            yield folder, im


def test_layout_is_complete(dataset):
    job, out, report = dataset
    assert report["complete"] and report["manifest"]["format"] == "bop"
    assert report["manifest"]["scenes_written"] == [0, 1]
    images = list(_images(out))
    assert len(images) == 4
    for folder, im in images:
        assert len(im.obj_ids) >= 3  # objects_per_scene [3, 5]
        for d in (bop.RGB_DIR, bop.DEPTH_DIR, bop.THICKNESS_DIR, bop.BACK_DEPTH_DIR):
            assert (folder / d / bop.image_name(im.im_id)).exists()
        assert cv2.imread(str(folder / bop.DEPTH_DIR / bop.image_name(im.im_id)), cv2.IMREAD_UNCHANGED).dtype == np.uint16
        assert bop.check_scene(folder) == []
    from xsection_toolkit.pipelines.validate import validate_dataset

    assert validate_dataset(out).ok  # the chunk markers and the scene folders
    info = bop.read_models_info(out)
    assert sorted(info) == list(range(1, len(job.objects) + 1))
    assert all(v["diameter"] > 10 for v in info.values())  # mm: the embedded objects are centimetres across


def test_coco_rle_decodes_to_mask_visib(dataset):
    from pycocotools import mask as mask_utils

    _, out, _ = dataset
    decoded = 0
    for folder in sorted((out / SPLIT).iterdir()):
        coco = json.loads((folder / bop.SCENE_GT_COCO).read_text())
        by_image: dict = {}
        for a in coco["annotations"]:
            by_image.setdefault(a["image_id"], []).append(a)
        for im in bop.read_scene(folder):
            visib = im.masks(visible=True)
            shown = [k for k in range(len(visib)) if visib[k].any()]
            anns = by_image.get(im.im_id, [])
            assert len(anns) == len(shown)
            for k, a in zip(shown, anns):
                assert a["category_id"] == im.obj_ids[k]
                rle = {"size": a["segmentation"]["size"], "counts": a["segmentation"]["counts"].encode()}
                m = mask_utils.decode(rle).astype(bool)
                np.testing.assert_array_equal(m, visib[k])
                assert a["area"] == int(visib[k].sum())
                decoded += 1
    assert decoded >= 6


def test_mask_visib_is_the_instance_pass_and_a_partition(dataset, rerender):
    _, out, _ = dataset
    for _, im in _images(out):
        visib = im.masks(visible=True)
        assert visib.sum(axis=0).max() <= 1  # no pixel in two visible masks
    folder = out / SPLIT / "000001"
    im = bop.read_scene(folder)[1]
    visib = im.masks(visible=True)
    inst = rerender["instance"]
    for k in range(len(im.obj_ids)):
        np.testing.assert_array_equal(visib[k], inst == k + 1)
    # Every object pixel is in one mask: the union is the instance pass without the support plane.
    np.testing.assert_array_equal(visib.any(axis=0), (inst > 0) & (inst <= len(im.obj_ids)))


def test_mask_contains_mask_visib_and_counts(dataset):
    _, out, _ = dataset
    occluded = 0
    for _, im in _images(out):
        visib, amodal = im.masks(True), im.masks(False)
        depth = im.depth_mm()
        assert not (visib & ~amodal).any()
        for k, info in enumerate(im.info):
            assert info["px_count_all"] == amodal[k].sum() and info["px_count_visib"] == visib[k].sum()
            assert info["px_count_valid"] == (visib[k] & (depth > 0)).sum()
            expected = info["px_count_visib"] / info["px_count_all"] if info["px_count_all"] else 0.0
            assert info["visib_fract"] == pytest.approx(expected, abs=1e-12)
            occluded += info["px_count_visib"] < info["px_count_all"]
            if visib[k].any():
                ys, xs = np.nonzero(visib[k])
                assert info["bbox_visib"] == [xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1]
    assert occluded >= 1  # the scenes have occlusion, so mask and mask_visib differ somewhere


def test_model_points_project_onto_amodal_masks(dataset):
    import trimesh

    _, out, _ = dataset
    checked = 0
    for _, im in _images(out):
        amodal = im.masks(visible=False)
        for k, obj_id in enumerate(im.obj_ids):
            pts = np.asarray(trimesh.load(bop.model_path(out, obj_id), force="mesh", process=False).vertices)
            T = im.camera_from_model[k]
            cam = pts @ T[:3, :3].T + T[:3, 3] * 1000.0  # mm, the BOP units of cam_t_m2c
            uv = (im.K @ (cam / cam[:, 2:3]).T).T[:, :2]
            u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
            h, w = amodal.shape[1:]
            inside = (cam[:, 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
            if inside.sum() < 20:
                continue
            grown = cv2.dilate(amodal[k].astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            assert grown[v[inside], u[inside]].mean() >= 0.98, (im.folder, im.im_id, k)
            checked += 1
    assert checked >= 6


def test_depth_and_extras_round_trip(dataset, rerender):
    _, out, _ = dataset
    im = bop.read_scene(out / SPLIT / "000001")[1]
    surface = rerender["instance"] > 0
    depth_mm = im.depth_mm()
    assert np.abs(depth_mm[surface] - rerender["depth"][surface] * 1000.0).max() <= 1.0
    on_object = surface & (rerender["instance"] <= len(im.obj_ids))
    thickness = rerender["thickness"] * 1000.0
    assert np.abs(im.extra_mm("thickness")[on_object] - thickness[on_object]).max() <= 0.1
    back = (rerender["depth"] + rerender["thickness"]) * 1000.0
    assert np.abs(im.extra_mm("back_depth")[on_object] - back[on_object]).max() <= 0.1
    assert thickness[on_object].max() > 10  # a real object, not an empty image
    assert (im.extra_mm("thickness")[~on_object] == 0).all()


def test_sixteen_bit_rule():
    assert bop.to_uint16(np.array([[0.0, 1.0]]), 0.05, "x").tolist() == [[0, 20]]
    with pytest.raises(bop.BopError, match="16 bits"):
        bop.to_uint16(np.array([[3300.0]]), 0.05, "x")  # 66000 units
    assert bop.to_uint16(np.array([[3300.0, 5.0]]), 0.05, "x", clip_to_zero=True).tolist() == [[0, 100]]


def test_rerun_skips_complete_chunks(dataset, renderer):
    from xsection_toolkit.pipelines import engine, scenes

    job, out, _ = dataset
    marker = out / "shards" / "shard-00000.h5"
    rgb = out / SPLIT / "000000" / bop.RGB_DIR / bop.image_name(0)
    before = (marker.stat().st_mtime_ns, rgb.stat().st_mtime_ns)
    assert job.num_shards == 2 and engine.pending_shards(job, out) == []
    report = scenes.run(job.config, out, progress=False, renderer=renderer)
    assert report["items_rendered"] == 0 and report["complete"]
    assert (marker.stat().st_mtime_ns, rgb.stat().st_mtime_ns) == before


def test_reader_reads_a_hand_written_scene(tmp_path):
    folder = tmp_path / "test" / "000003"
    for d in ("rgb", "depth", "mask", "mask_visib"):
        (folder / d).mkdir(parents=True)
    K = [500.0, 0.0, 31.5, 0.0, 510.0, 23.5, 0.0, 0.0, 1.0]
    c, s = np.cos(0.3), np.sin(0.3)
    R = [c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0]
    (folder / "scene_camera.json").write_text(json.dumps({"7": {
        "cam_K": K, "depth_scale": 0.1, "cam_R_w2c": R, "cam_t_w2c": [10.0, -20.0, 700.0]}}))
    (folder / "scene_gt.json").write_text(json.dumps({"7": [
        {"cam_R_m2c": R, "cam_t_m2c": [1.0, 2.0, 500.0], "obj_id": 4},
        {"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [-50.0, 0.0, 800.0], "obj_id": 4}]}))
    depth = np.zeros((48, 64), np.uint16)
    depth[10:20, 5:15] = 5000  # 500 mm at 0.1 mm per unit
    cv2.imwrite(str(folder / "depth" / "000007.png"), depth)
    cv2.imwrite(str(folder / "rgb" / "000007.png"), np.full((48, 64, 3), (0, 0, 255), np.uint8))  # BGR red
    for k, (y0, x0) in enumerate(((10, 5), (30, 40))):
        m = np.zeros((48, 64), np.uint8)
        m[y0:y0 + 10, x0:x0 + 10] = 255
        cv2.imwrite(str(folder / "mask" / f"000007_{k:06d}.png"), m)
        m[y0:y0 + 5] = 0
        cv2.imwrite(str(folder / "mask_visib" / f"000007_{k:06d}.png"), m)

    (im,) = bop.read_scene(folder)
    assert im.im_id == 7 and im.obj_ids.tolist() == [4, 4]
    np.testing.assert_allclose(im.K, np.reshape(K, (3, 3)))
    np.testing.assert_allclose(im.camera_from_model[0][:3, :3], np.reshape(R, (3, 3)))
    np.testing.assert_allclose(im.camera_from_model[0][:3, 3], [0.001, 0.002, 0.5])
    np.testing.assert_allclose(im.camera_from_model[1][:3, 3], [-0.05, 0.0, 0.8])
    # world_from_camera inverts the stored world-to-camera transform (metres).
    w2c = np.eye(4)
    w2c[:3, :3], w2c[:3, 3] = np.reshape(R, (3, 3)), [0.01, -0.02, 0.7]
    np.testing.assert_allclose(im.world_from_camera @ w2c, np.eye(4), atol=1e-12)
    assert im.depth_mm()[12, 7] == pytest.approx(500.0) and im.depth_mm()[0, 0] == 0
    assert im.rgb()[0, 0].tolist() == [255, 0, 0]
    amodal, visib = im.masks(False), im.masks(True)
    assert amodal.shape == (2, 48, 64) and amodal[0].sum() == 100 and visib[0].sum() == 50
    assert amodal[1, 30, 40] and not visib[1, 30, 40] and visib[1, 39, 49]
    assert bop.check_scene(folder) == []
    overlap = np.zeros((48, 64), np.uint8)
    overlap[15:20, 5:15] = 255  # object 0's visible pixels in object 1's visible mask too
    cv2.imwrite(str(folder / "mask_visib" / "000007_000001.png"), overlap)
    assert any("overlap" in p for p in bop.check_scene(folder))


def test_layers_round_trip_within_a_tenth_of_a_mm(dataset, rerender):
    job, out, report = dataset
    assert report["manifest"]["layout_version"] == bop.LAYOUT_VERSION and report["manifest"]["num_layers"] == 2
    im = bop.read_scene(out / SPLIT / "000001")[1]
    assert im.num_layers == 2 and im.camera["layers_scale"] == job.settings["extra_scale_mm"]
    layers = im.layers_mm()  # (L, 2, H, W) mm
    on_object = (rerender["instance"] > 0) & (rerender["instance"] <= len(im.obj_ids))
    rendered = rerender["layers"].transpose(2, 3, 0, 1) * 1000.0  # (H, W, L, 2) m -> (L, 2, H, W) mm
    assert np.abs(layers[:, :, on_object] - rendered[:, :, on_object]).max() <= 0.1
    assert (layers[:, :, ~on_object] == 0).all()  # object pixels only, as the other extras
    # Behind each object lies more matter (the support plane's slab, or another object): a second interval.
    assert (layers[1, 1][on_object] > 0).mean() > 0.5
    for _, image in _images(out):
        assert bop.layer_problems(image, image.masks(True).any(axis=0)) == []


def test_broken_layers_are_named_by_check_scene_and_validate(dataset, tmp_path):
    from xsection_toolkit.pipelines.validate import validate_dataset

    _, out, _ = dataset
    root = tmp_path / "copy"
    shutil.copytree(out, root)
    folder = root / SPLIT / "000000"
    layer_dir = folder / bop.LAYERS_DIR
    paths = {(k, end): layer_dir / bop.layer_name(0, k, end) for k in (0, 1) for end in ("in", "out")}
    original = {key: cv2.imread(str(p), cv2.IMREAD_UNCHANGED) for key, p in paths.items()}
    visible = bop.read_scene(folder)[0].masks(True).any(axis=0)
    assert bop.check_scene(folder) == []

    def broken(changes: dict) -> list[str]:
        for key, image in changes.items():
            cv2.imwrite(str(paths[key]), image)
        try:
            return bop.check_scene(folder)
        finally:
            for key, image in original.items():
                cv2.imwrite(str(paths[key]), image)

    ys, xs = np.nonzero(original[0, "in"] > 0)
    y, x = ys[len(ys) // 2], xs[len(xs) // 2]
    swapped_in, swapped_out = original[0, "in"].copy(), original[0, "out"].copy()
    swapped_in[y, x], swapped_out[y, x] = original[0, "out"][y, x], original[0, "in"][y, x]
    assert any("entry > exit" in p for p in broken({(0, "in"): swapped_in, (0, "out"): swapped_out}))
    shifted = original[0, "in"].copy()
    shifted[y, x] += 100  # 5 mm at 0.05 mm per unit, still before the exit
    assert any("layer 0 differs from depth" in p for p in broken({(0, "in"): shifted}))
    early = original[1, "in"].copy()
    early[y, x] = original[0, "in"][y, x]  # layer 1 entering before layer 0 leaves
    assert any("out of order" in p for p in broken({(1, "in"): early}))
    stray_in, stray_out = original[1, "in"].copy(), original[1, "out"].copy()
    yo, xo = np.argwhere(~visible)[0]
    stray_in[yo, xo], stray_out[yo, xo] = 9000, 9100
    assert any("outside every visible mask" in p for p in broken({(1, "in"): stray_in, (1, "out"): stray_out}))
    cv2.imwrite(str(paths[0, "in"]), shifted)
    report = validate_dataset(root)
    assert not report.ok and any("layer 0 differs from depth" in p for p in report.problems)
    paths[1, "out"].unlink()
    assert any(f"{paths[1, 'out']}: missing" in p for p in bop.check_scene(folder))
    manifest = json.loads((root / "manifest.json").read_text())
    (root / "manifest.json").write_text(json.dumps({**manifest, "layout_version": bop.LAYOUT_VERSION + 1}))
    assert any("field 'layout_version'" in p for p in validate_dataset(root, checksums=False).problems)


def test_scenes_refuse_another_output_format_and_keep_their_hash():
    from xsection_toolkit.dataset_spec.config import ConfigError
    from xsection_toolkit.pipelines import scenes

    with pytest.raises(ConfigError, match="field 'output.format': xsection scenes writes the BOP layout"):
        scenes.load_scenes_config(None, {"output": {"format": "webdataset"}})
    cfg = Path(__file__).parents[1] / "configs" / "scenes.yaml"
    small = {"objects": {"type": "embedded", "names": ["sugar_box", "mustard_bottle"]}, "background": {"type": "none"}}
    plain = scenes.ScenesJob(scenes.load_scenes_config(cfg, small), "unused")
    named = scenes.ScenesJob(scenes.load_scenes_config(cfg, {**small, "output": {"format": "hdf5"}}), "unused")
    assert plain.config_hash == named.config_hash


def test_view_shows_a_rendered_frame_with_its_masks_and_layers(dataset, tmp_path):
    from xsection_toolkit.pipelines import view

    _, out, _ = dataset
    (path,) = view.write_views(out, [3], save=tmp_path)  # the dataset folder: images of scenes 0 and 1 in turn
    assert path.name == "000001_000001.png"
    img = cv2.imread(str(path))[..., ::-1]
    im = bop.read_scene(out / SPLIT / "000001")[1]
    h, w = 120, 160
    bar = 64
    # rgb | depth + bar | masks | thickness + bar | layer 0 | layer 1 + bar, under an 18 px header
    assert img.shape == (18 + h, 6 * w + 3 * bar + 5 * 2, 3), img.shape
    m0 = 2 * w + bar + 2 * 2
    tile = img[18:, m0:m0 + w]
    visib, amodal = im.masks(True), im.masks(False)
    inside = ~np.any([view.amodal_outline(a) for a in amodal], axis=0)
    inside[:16] = False  # under the title
    for k in range(len(visib)):
        assert (tile[visib[k] & inside] == view.instance_color(k)).all(), k
    assert (tile[~visib.any(axis=0) & inside] == 0).all()


def test_layers_of_a_hand_written_scene_are_read_and_bad_records_named(tmp_path):
    folder = tmp_path / "test" / "000000"
    for d in ("rgb", "depth", "mask", "mask_visib", "thickness", "back_depth", "layers"):
        (folder / d).mkdir(parents=True)
    cam = {"cam_K": [50.0, 0, 15.5, 0, 50.0, 11.5, 0, 0, 1], "depth_scale": 0.1, "thickness_scale": 0.05,
           "back_depth_scale": 0.05, "num_layers": 2, "layers_scale": 0.05}
    (folder / "scene_camera.json").write_text(json.dumps({"0": cam}))
    (folder / "scene_gt.json").write_text(json.dumps({"0": [
        {"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0.0, 0.0, 500.0], "obj_id": 1}]}))
    on = np.zeros((24, 32), bool)
    on[5:15, 8:20] = True

    def png(rel: str, mm: float, scale: float, where=on) -> None:
        cv2.imwrite(str(folder / rel), np.where(where, round(mm / scale), 0).astype(np.uint16))

    png("depth/000000.png", 500.0, 0.1)
    png("thickness/000000.png", 20.0, 0.05)
    png("back_depth/000000.png", 520.0, 0.05)
    png("layers/000000_000000_in.png", 500.0, 0.05)
    png("layers/000000_000000_out.png", 520.0, 0.05)
    half = on.copy()
    half[:, 14:] = False
    png("layers/000000_000001_in.png", 560.0, 0.05, half)
    png("layers/000000_000001_out.png", 580.0, 0.05, half)
    for d in ("mask", "mask_visib"):
        cv2.imwrite(str(folder / d / "000000_000000.png"), on.astype(np.uint8) * 255)
    cv2.imwrite(str(folder / "rgb" / "000000.png"), np.zeros((24, 32, 3), np.uint8))

    (im,) = bop.read_scene(folder)
    layers = im.layers_mm()
    assert layers.shape == (2, 2, 24, 32) and im.num_layers == 2
    assert layers[0, :, 7, 10].tolist() == [500.0, 520.0] and layers[1, :, 7, 10].tolist() == [560.0, 580.0]
    assert (layers[1][:, ~half] == 0).all()
    assert bop.check_scene(folder) == []
    for field, value in (("num_layers", 10**9), ("num_layers", 1), ("layers_scale", "x")):
        (folder / "scene_camera.json").write_text(json.dumps({"0": {**cam, field: value}}))
        problems = bop.check_scene(folder)
        assert len(problems) == 1 and f"field '{field}'" in problems[0] and "scene_camera.json" in problems[0]


@pytest.mark.blender
def test_scenes_command_previews_its_frames_and_validates(tmp_path):
    import subprocess
    import sys

    import yaml

    cfg = yaml.safe_load((Path(__file__).parents[1] / "configs" / "scenes.yaml").read_text())
    cfg.update(image={"width": 80, "height": 60, "intrinsics": "nyu"}, background={"type": "none"})
    cfg["render"].update(samples=1, denoise=False)
    (tmp_path / "tiny.yaml").write_text(yaml.safe_dump(cfg))
    out = tmp_path / "out"
    cli = [sys.executable, "-m", "xsection_toolkit.cli"]
    r = subprocess.run([*cli, "scenes", "--config", str(tmp_path / "tiny.yaml"), "--out", str(out), "--num-scenes", "1",
                        "--views", "2", "--preview", "--quiet"], capture_output=True, text=True, timeout=600, check=False)
    assert r.returncode == 0, r.stderr
    views = sorted(p.name for p in (out / "previews" / "view").glob("*.png"))
    assert views == ["000000_000000.png", "000000_000001.png"]
    assert all(f"wrote {out / 'previews' / 'view' / v}" in r.stdout for v in views)
    r = subprocess.run([*cli, "validate", str(out)], capture_output=True, text=True, timeout=300, check=False)
    assert r.returncode == 0 and ": OK:" in r.stdout, r.stdout + r.stderr
