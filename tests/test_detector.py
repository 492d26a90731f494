"""The detector stage (``trainer/detector.py``): class-agnostic Mask R-CNN instances, weights checks, mask AP, and
``xsection train-detector`` on tiny BOP-layout scenes written here (NumPy rectangles and discs on noise; the
layout is written from the BOP format's description with json and cv2, sharing nothing with the reader)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from xsection_toolkit.trainer import detector as det

W, H = 96, 72


def write_bop_scenes(root, scenes=2, images=4, seed=0):
    """``root/train_pbr/<scene>/`` with scene_camera.json, scene_gt.json, rgb/ and mask_visib/: each image 2-3
    objects (a rectangle, a disc, maybe a second rectangle) in flat colours over noise; returns the masks per
    image, (N, H, W) bool, in scene / image order."""
    rng = np.random.default_rng(seed)
    truth = []
    for s in range(scenes):
        folder = root / "train_pbr" / f"{s:06d}"
        (folder / "rgb").mkdir(parents=True)
        (folder / "mask_visib").mkdir()
        cameras, gts = {}, {}
        for im in range(images):
            img = rng.integers(0, 256, (H, W, 3)).astype(np.uint8)
            yy, xx = np.mgrid[:H, :W]
            masks = []
            x0, y0 = rng.integers(4, 30), rng.integers(4, 25)
            masks.append((xx >= x0) & (xx < x0 + 22) & (yy >= y0) & (yy < y0 + 18))
            cx, cy = rng.integers(60, 84), rng.integers(20, 52)
            masks.append((xx - cx) ** 2 + (yy - cy) ** 2 < 11 ** 2)
            if im % 2:
                masks.append((xx >= 30) & (xx < 50) & (yy >= 55) & (yy < 68))
            visible = []
            for k, m in enumerate(masks):
                m = m & ~np.any(masks[k + 1:], axis=0) if k + 1 < len(masks) else m  # later objects in front
                img[m] = rng.integers(0, 256, 3)
                visible.append(m)
                cv2.imwrite(str(folder / "mask_visib" / f"{im:06d}_{k:06d}.png"), m.astype(np.uint8) * 255)
            cv2.imwrite(str(folder / "rgb" / f"{im:06d}.png"), img[..., ::-1])
            cameras[str(im)] = {"cam_K": [80.0, 0, 47.5, 0, 80.0, 35.5, 0, 0, 1], "depth_scale": 0.1}
            gts[str(im)] = [{"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 500], "obj_id": k + 1}
                            for k in range(len(masks))]
            truth.append(np.array(visible))
        (folder / "scene_camera.json").write_text(json.dumps(cameras))
        (folder / "scene_gt.json").write_text(json.dumps(gts))
    return truth


def box(x0, y0, x1, y1, shape=(40, 40)):
    m = np.zeros(shape, bool)
    m[y0:y1, x0:x1] = True
    return m


# --- instances and AP ------------------------------------------------------------------------------------------


def test_instances_are_class_agnostic_thresholded_and_the_higher_score_wins():
    probs = np.zeros((4, 10, 10), np.float32)
    probs[0, 2:6, 2:6] = 0.9  # score 0.6
    probs[1, 4:8, 4:8] = 0.8  # score 0.95: wins the overlap
    probs[2, 0:2, 0:2] = 0.4  # mask below 0.5: no pixel
    probs[3, 8:, 8:] = 0.9  # score below the threshold
    out = det.instances_from_detections(np.array([0.6, 0.95, 0.9, 0.3]), probs, score_threshold=0.5)
    assert out.dtype == np.uint16 and out.shape == (10, 10)
    assert out[5, 5] == 1 and out[2, 2] == 2 and out[0, 0] == 0 and out[9, 9] == 0
    assert sorted(np.unique(out).tolist()) == [0, 1, 2]  # no gap for the empty detection
    assert (out == 2).sum() == 16 - 4 and (out == 1).sum() == 16


def test_mask_ap_is_one_for_perfect_and_zero_for_no_detections():
    gts = [np.array([box(2, 2, 12, 12), box(20, 20, 35, 30)]), np.array([box(5, 5, 25, 15)])]
    perfect = [(np.array([0.9, 0.8]), g) for g in gts[:1]] + [(np.array([0.7]), gts[1])]
    m = det.mask_ap(gts, perfect)
    assert m["AP"] == pytest.approx(1.0) and m["AP50"] == pytest.approx(1.0) and m["instances"] == 3
    empty = [(np.zeros(0), np.zeros((0, 40, 40), bool))] * 2
    assert det.mask_ap(gts, empty)["AP"] == 0.0
    # A spurious detection in an empty region, scored below the true ones, leaves the AP at 1.
    extra = [(np.array([0.9, 0.8, 0.1]), np.concatenate([gts[0], box(30, 0, 40, 8)[None]])), perfect[1]]
    assert det.mask_ap(gts, extra)["AP"] == pytest.approx(1.0)


def test_mask_ap_follows_cocos_iou_thresholds():
    gt = [np.array([box(0, 0, 10, 10)])]
    # IoU 60/100 = 0.6 passes the thresholds 0.50, 0.55, 0.60 of COCO's ten (0.50:0.05:0.95): AP = 3/10.
    m = det.mask_ap(gt, [(np.array([0.9]), np.array([box(0, 0, 6, 10)]))])
    assert m["AP50"] == pytest.approx(1.0) and m["AP75"] == 0.0 and m["AP"] == pytest.approx(0.3)
    # Masks, not boxes: an L (52 of its box's 100 pixels) inside a filled box has box IoU 1, mask IoU 0.52, so
    # it passes 0.50 only; a thinner L (28 pixels) passes nothing.
    ell = box(0, 0, 10, 4) | box(0, 0, 2, 10)
    assert ell.sum() == 52
    m = det.mask_ap([np.array([ell])], [(np.array([0.9]), np.array([box(0, 0, 10, 10)]))])
    assert m["AP50"] == pytest.approx(1.0) and m["AP"] == pytest.approx(0.1)
    ell = box(0, 0, 10, 2) | box(0, 0, 2, 10)
    m = det.mask_ap([np.array([ell])], [(np.array([0.9]), np.array([box(0, 0, 10, 10)]))])
    assert m["AP50"] == 0.0
    # Ranked below a miss, the hit comes at precision 1/2: AP50 = 0.5 (COCO interpolates precision).
    two = np.array([box(20, 20, 30, 30), box(0, 0, 10, 10)])
    m = det.mask_ap(gt, [(np.array([0.9, 0.5]), two)])
    assert m["AP50"] == pytest.approx(0.5, abs=0.01)


# --- weights files -------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_v2_state():
    torch.manual_seed(0)
    return det.build_model(2, 72, 96).state_dict()


def test_missing_weights_say_where_to_put_them_and_never_download(tmp_path, monkeypatch):
    def no_download(*a, **k):
        raise AssertionError("a download was attempted")

    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", no_download)
    monkeypatch.setattr(torch.hub, "download_url_to_file", no_download)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    with pytest.raises(det.DetectorError) as e:
        det.load_detector(tmp_path / "nope.pth")
    msg = str(e.value)
    assert "nope.pth" in msg and det.COCO_WEIGHTS_FILE in msg and str(tmp_path / "torch" / "hub" / "checkpoints") in msg
    with pytest.raises(det.DetectorError, match="maskrcnn_resnet50_fpn_v2_coco-73cbd019.pth: Mask R-CNN weights not"):
        det.load_detector(None)  # the default place: torch's hub cache


@pytest.mark.slow  # builds three models: seconds each on a loaded CPU
def test_weights_of_another_architecture_name_the_file_and_the_first_mismatched_key(tmp_path, tiny_v2_state):
    from torchvision.models.detection import maskrcnn_resnet50_fpn

    v1 = tmp_path / "v1.pth"
    torch.save(maskrcnn_resnet50_fpn(weights=None, weights_backbone=None, num_classes=2).state_dict(), v1)
    with pytest.raises(det.DetectorError, match=r"v1\.pth: not maskrcnn_resnet50_fpn_v2 weights: first mismatched key"):
        det.load_detector(v1)
    renamed = dict(tiny_v2_state)
    renamed["backbone.body.conv1.weight_x"] = renamed.pop("backbone.body.conv1.weight")
    torch.save(renamed, tmp_path / "renamed.pth")
    with pytest.raises(det.DetectorError, match=r"renamed\.pth: .*'backbone\.body\.conv1\.weight' is missing"):
        det.load_detector(tmp_path / "renamed.pth")
    torch.save({"format": det.FORMAT, "state_dict": [1, 2]}, tmp_path / "list.pth")
    with pytest.raises(det.DetectorError, match=r"list\.pth: field 'state_dict'"):
        det.load_detector(tmp_path / "list.pth")


class Payload:
    def __reduce__(self):
        return (print, ("this would run",))


def test_a_pickled_object_in_a_weights_file_is_refused(tmp_path):
    torch.save({"model": Payload()}, tmp_path / "evil.pth")
    with pytest.raises(det.DetectorError, match=r"evil\.pth: refused"):
        det.read_weights(tmp_path / "evil.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a zip")
    with pytest.raises(det.DetectorError, match=r"junk\.pth: not a readable torch weights file"):
        det.read_weights(tmp_path / "junk.pth")


@pytest.mark.slow
def test_torchvision_coco_layout_loads_with_its_91_classes(tmp_path):
    # torchvision's COCO file is a bare state dict of the 91-class model: it loads as one.
    torch.manual_seed(0)
    torch.save(det.build_model(91).state_dict(), tmp_path / det.COCO_WEIGHTS_FILE)
    model = det.load_detector(tmp_path / det.COCO_WEIGHTS_FILE)
    assert model.roi_heads.box_predictor.cls_score.out_features == 91 and not model.training
    assert model.transform.min_size == (800,)


def test_train_detector_flags_are_validated(tmp_path, capsys):
    from xsection_toolkit.cli import main

    write_bop_scenes(tmp_path / "scenes", scenes=2, images=1)
    for flag in ("--max-steps", "--batch-size", "--image-size"):
        assert main(["train-detector", str(tmp_path / "scenes"), "--out", str(tmp_path / "w.pt"), flag, "0"]) == 2
        assert f"{flag} 0: must be a positive integer" in capsys.readouterr().err
    assert main(["train-detector", str(tmp_path), "--out", str(tmp_path / "w.pt"), "--max-steps", "1"]) == 2
    assert "no BOP scene" in capsys.readouterr().err
    assert not (tmp_path / "w.pt").exists()


def test_scenes_are_held_out_whole():
    scenes = [f"s{i}" for i in range(8)]
    train, val = det.split_scenes(scenes, 0.25, seed=0)
    assert len(val) == 2 and not set(train) & set(val) and sorted(train + val) == scenes
    with pytest.raises(det.DetectorError, match="need at least 2"):
        det.split_scenes(["only"], 0.25, 0)


# --- training, and the weights in xsection reconstruct --------------------------------------------------------------


@pytest.mark.train
def test_train_detector_writes_weights_that_reconstruct_loads(tmp_path):
    from tum_fixture import write_tum

    from xsection_toolkit.experiments.reconstruct import reconstruct

    truth = write_bop_scenes(tmp_path / "scenes", scenes=2, images=4)
    out = tmp_path / "detector.pt"
    config = det.DetectorTrainConfig(max_steps=3, batch_size=2, image_size=72, val_fraction=0.5)
    report = det.train_detector([tmp_path / "scenes"], out, config, progress=False)
    assert out.is_file() and json.loads(out.with_suffix(".json").read_text())["steps"] == 3
    assert report["train_images"] == 4 and report["held_out_images"] == 4
    held_out = int(Path(report["held_out_scenes"][0]).name)
    assert report["metrics"]["instances"] == sum(len(t) for t in truth[4 * held_out:4 * held_out + 4])
    assert 0.0 <= report["metrics"]["AP"] <= 1.0
    model = det.load_detector(out)
    assert model.transform.min_size == (72,) and model.roi_heads.box_predictor.cls_score.out_features == 2

    # Three steps teach little, and what they teach depends on the CPU's summation order and thread count (with
    # one thread every box and score can vanish). So make the heads ignore the trained features: every proposal an
    # object (class bias) with a full mask (mask bias), the anchors' and proposals' boxes kept as they are, and run
    # those weights through reconstruct.
    state, meta = det.read_weights(out)
    for head in ("roi_heads.box_predictor.cls_score", "roi_heads.mask_predictor.mask_fcn_logits"):
        state[f"{head}.weight"] = torch.zeros_like(state[f"{head}.weight"])
        state[f"{head}.bias"] = torch.tensor([-20.0, 20.0])
    for head in ("rpn.head.bbox_pred", "roi_heads.box_predictor.bbox_pred"):
        for name in ("weight", "bias"):
            state[f"{head}.{name}"] = torch.zeros_like(state[f"{head}.{name}"])
    torch.save({**meta, "state_dict": state}, tmp_path / "eager.pt")
    depth = np.full((H, W), 0.8, np.float32)
    rgb = cv2.imread(str(tmp_path / "scenes" / "train_pbr" / "000000" / "rgb" / "000000.png"))[..., ::-1]
    T = np.eye(4)
    write_tum(tmp_path / "tum", [depth] * 2, [rgb] * 2, [1.0, 1.1], [1.0, 1.1], [0.95, 1.05, 1.15], [T] * 3)
    rep = reconstruct(tmp_path / "tum", tmp_path / "rec", intrinsics="80,80,47.5,35.5", masks="maskrcnn",
                      detector_weights=tmp_path / "eager.pt", score_threshold=0.5, no_thickness=True,
                      voxel_size=0.01, progress=False)
    assert rep["masks"] == "maskrcnn" and rep["frames"]["used"] == 2
    from xsection_toolkit.experiments.reconstruct import ReconstructError

    with pytest.raises(ReconstructError, match=r"--score-threshold 1\.5: must lie in \[0, 1\)"):
        reconstruct(tmp_path / "tum", tmp_path / "rec3", intrinsics="80,80,47.5,35.5", masks="maskrcnn",
                    detector_weights=tmp_path / "eager.pt", score_threshold=1.5, no_thickness=True, progress=False)
    with pytest.raises(det.DetectorError, match=r"missing\.pt: Mask R-CNN weights not found"):
        reconstruct(tmp_path / "tum", tmp_path / "rec2", intrinsics="80,80,47.5,35.5", masks="maskrcnn",
                    detector_weights=tmp_path / "missing.pt", no_thickness=True, progress=False)
