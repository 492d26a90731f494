"""The detector stage: torchvision's Mask R-CNN (``maskrcnn_resnet50_fpn_v2``, Li et al. 2021), class-agnostic.

- :func:`load_detector` + :func:`segmenter`: per-frame instance images for ``xsection reconstruct --masks
  maskrcnn``. Every detection scoring above the threshold counts as an object, whatever its class; its mask is
  the pixels whose mask probability exceeds ``mask_threshold``; where masks overlap the higher score wins. The
  result is the (H, W) uint16 image the ``labels`` and ``DIR`` mask sources give (0 = background, instances
  1..M by falling score).
- ``xsection train-detector``: fine-tunes the model with two classes (background, object) on the full-frame
  renders ``xsection scenes`` writes in the BOP layout (``rgb/``, ``mask_visib/``, ``scene_gt.json``;
  :mod:`xsection_toolkit.dataset_spec.bop`), holds whole scenes out, and reports mask AP (COCO's
  ``COCOeval``, ``iouType="segm"``) on their images.

Weights files are read with ``torch.load(weights_only=True)`` (tensors and plain values; nothing is unpickled)
and are either torchvision's COCO file (a bare state dict, 91 classes; ``COCO_WEIGHTS_FILE``) or this module's
own (``{"format": FORMAT, "state_dict", "num_classes", "min_size", "max_size", "metrics", "settings"}``). Nothing
is ever downloaded: the model is built with ``weights=None, weights_backbone=None`` and the file is the user's.
"""

from __future__ import annotations

import argparse
import json
import math
import pickle
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from xsection_toolkit.dataset_spec import bop
from xsection_toolkit.dataset_spec.files import atomic_write

FORMAT = "xsection-detector/1"
COCO_WEIGHTS_FILE = "maskrcnn_resnet50_fpn_v2_coco-73cbd019.pth"
COCO_WEIGHTS_URL = f"https://download.pytorch.org/models/{COCO_WEIGHTS_FILE}"
MAX_WEIGHTS_BYTES = 1 << 30  # the COCO file is about 185 MB; anything far larger is not one
# The class head (box classifier, box regression per class, mask logits per class): replaced for other classes.
CLASS_HEAD = ("roi_heads.box_predictor.", "roi_heads.mask_predictor.mask_fcn_logits.")
MIN_INSTANCE_PIXELS = 16  # a visible sliver smaller than this is no trainable (or fair to score) instance
# Proposal and sampling counts for the toolkit's scenes (a few objects per small image) instead of COCO's crowds:
# the v2 box head runs four 3x3 convolutions per proposal, so torchvision's 2000 training / 1000 test proposals
# and 512 sampled boxes per image cost far more than the backbone on a CPU. Stored in the weights file.
SCENE_HEADS = {"rpn_pre_nms_top_n_train": 1000, "rpn_post_nms_top_n_train": 300, "rpn_pre_nms_top_n_test": 500,
               "rpn_post_nms_top_n_test": 150, "box_batch_size_per_image": 64, "box_detections_per_img": 50}


class DetectorError(ValueError):
    """A weights file or detector input that cannot be used; the message names the file and the field."""


def default_weights_path() -> Path:
    """Where torchvision keeps ``COCO_WEIGHTS_FILE``: ``<torch hub dir>/checkpoints/``."""
    return Path(torch.hub.get_dir()) / "checkpoints" / COCO_WEIGHTS_FILE


def build_model(num_classes: int, min_size: int = 800, max_size: int = 1333, **heads) -> torch.nn.Module:
    """Mask R-CNN ResNet-50-FPN v2 with ``num_classes`` (background included), untrained, nothing downloaded;
    the model's transform scales each image's shorter side to ``min_size`` px (the longer one at most
    ``max_size``); ``heads``: proposal and sampling counts (``SCENE_HEADS``), torchvision's defaults otherwise."""
    from torchvision.models.detection import maskrcnn_resnet50_fpn_v2

    return maskrcnn_resnet50_fpn_v2(weights=None, weights_backbone=None, num_classes=int(num_classes),
                                    min_size=int(min_size), max_size=int(max_size), **heads)


def read_weights(path: Path | None) -> tuple[dict, dict]:
    """(state dict, metadata) of a weights file (module docstring); metadata is empty for torchvision's file.

    Raises
    ------
    DetectorError
        Missing (saying where to put torchvision's COCO file), too large, not a torch file, or not a state dict.
    """
    path = default_weights_path() if path is None else Path(path)
    if not path.is_file():
        raise DetectorError(
            f"{path}: Mask R-CNN weights not found. Put torchvision's COCO weights file {COCO_WEIGHTS_FILE} "
            f"({COCO_WEIGHTS_URL}) at {default_weights_path()} or pass its path with --detector-weights, or "
            "train weights with xsection train-detector; nothing is downloaded")
    size = path.stat().st_size
    if size > MAX_WEIGHTS_BYTES:
        raise DetectorError(f"{path}: {size / 2**20:.0f} MiB, larger than any Mask R-CNN weights file "
                            f"({MAX_WEIGHTS_BYTES / 2**20:.0f} MiB at most)")
    unreadable = f"{path}: not a readable torch weights file (truncated, or not written by torch.save)"
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        try:  # a file torch.save wrote that references Python objects, or no torch file at all
            unsafe = torch.serialization.get_unsafe_globals_in_checkpoint(path)
        except Exception:
            raise DetectorError(unreadable) from None
        if not unsafe:
            raise DetectorError(unreadable) from None
        raise DetectorError(f"{path}: refused: it references Python objects ({', '.join(sorted(unsafe))}) beyond "
                            "tensors and plain values, and loading them could run code") from None
    except Exception:
        raise DetectorError(unreadable) from None
    if isinstance(obj, dict) and obj.get("format") == FORMAT:
        state, meta = obj.get("state_dict"), {k: v for k, v in obj.items() if k != "state_dict"}
    else:
        state, meta = obj, {}
    if not isinstance(state, dict) or not state or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise DetectorError(f"{path}: field 'state_dict': not a dict of tensors (a Mask R-CNN state dict)")
    return state, meta


def check_state(model: torch.nn.Module, state: dict, path: Path, skip: tuple = ()) -> None:
    """Raise DetectorError naming ``path`` and the first key of ``model`` (in its order) that ``state`` lacks or
    holds in another shape, or the first key ``state`` has and the model not; keys starting with ``skip``
    are not compared."""
    expected = model.state_dict()
    for key, value in expected.items():
        if key.startswith(skip):
            continue
        if key not in state:
            raise DetectorError(f"{path}: not maskrcnn_resnet50_fpn_v2 weights: first mismatched key {key!r} "
                                "is missing from the file")
        if tuple(state[key].shape) != tuple(value.shape):
            raise DetectorError(f"{path}: not maskrcnn_resnet50_fpn_v2 weights: first mismatched key {key!r} has "
                                f"shape {tuple(state[key].shape)}, the model {tuple(value.shape)}")
    for key in state:
        if key not in expected and not key.startswith(skip):
            raise DetectorError(f"{path}: not maskrcnn_resnet50_fpn_v2 weights: first mismatched key {key!r} is "
                                "not in the model")


def _num_classes(state: dict, path: Path) -> int:
    key = "roi_heads.box_predictor.cls_score.weight"
    if key not in state or state[key].ndim != 2:
        raise DetectorError(f"{path}: not maskrcnn_resnet50_fpn_v2 weights: first mismatched key {key!r} is "
                            "missing from the file")
    return int(state[key].shape[0])


def load_detector(path: Path | None, device="cpu", min_size: int | None = None,
                  max_size: int | None = None) -> torch.nn.Module:
    """The Mask R-CNN of a weights file (None: ``default_weights_path()``), in eval mode on ``device``.

    ``min_size`` / ``max_size``: the transform's image sizes; default: the file's own (fine-tuned weights), else
    torchvision's 800 / 1333.
    """
    path = default_weights_path() if path is None else Path(path)
    state, meta = read_weights(path)
    heads = meta.get("heads", {})
    if not isinstance(heads, dict) or not set(heads) <= set(SCENE_HEADS) or \
            not all(isinstance(v, int) and v > 0 for v in heads.values()):
        raise DetectorError(f"{path}: field 'heads': expected positive integers for {sorted(SCENE_HEADS)}")
    model = build_model(_num_classes(state, path), min_size or int(meta.get("min_size", 800)),
                        max_size or int(meta.get("max_size", 1333)), **heads)
    check_state(model, state, path)
    model.load_state_dict(state)
    return model.to(device).eval()


def _to_tensor(rgb: np.ndarray, device) -> torch.Tensor:
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] < 3 or rgb.dtype != np.uint8:
        raise DetectorError(f"detector input: expected (H, W, 3) uint8 RGB, got {rgb.dtype} {rgb.shape}")
    return torch.from_numpy(np.ascontiguousarray(rgb[..., :3])).to(device).permute(2, 0, 1).float() / 255.0


def instances_from_detections(scores: np.ndarray, masks: np.ndarray, score_threshold: float = 0.5,
                              mask_threshold: float = 0.5) -> np.ndarray:
    """(H, W) uint16 instance image from detections: ``scores`` (N,), ``masks`` (N, H, W) float probabilities.

    Detections scoring above ``score_threshold`` are kept, their pixels above ``mask_threshold``; where they
    overlap the higher score wins; ids 1..M follow falling score with no gaps (a detection left with no pixel
    gets none); 0 = background.
    """
    scores = np.asarray(scores, np.float64).reshape(-1)
    masks = np.asarray(masks)
    out = np.zeros(masks.shape[1:], np.uint16)
    keep = [int(k) for k in np.argsort(-scores, kind="stable") if scores[k] > score_threshold]
    next_id = 1
    for k in keep:  # best first: later (lower-scoring) detections only fill what is still background
        pixels = (masks[k] > mask_threshold) & (out == 0)
        if pixels.any() and next_id <= np.iinfo(np.uint16).max:
            out[pixels] = next_id
            next_id += 1
    return out


def segmenter(model: torch.nn.Module, device="cpu", score_threshold: float = 0.5, mask_threshold: float = 0.5):
    """``segment(rgb (H, W, 3) uint8) -> (H, W) uint16`` instances of ``model`` (class-agnostic, module
    docstring)."""

    @torch.no_grad()
    def segment(rgb: np.ndarray) -> np.ndarray:
        out = model([_to_tensor(rgb, device)])[0]
        return instances_from_detections(out["scores"].cpu().numpy(), out["masks"][:, 0].cpu().numpy(),
                                          score_threshold, mask_threshold)

    return segment


# --- mask AP ------------------------------------------------------------------------------------------------------


def mask_ap(ground_truth: list, detections: list) -> dict:
    """COCO mask AP (``pycocotools`` ``COCOeval``, ``iouType="segm"``, one class) of ``detections``.

    Parameters
    ----------
    ground_truth : list of (N_i, H, W) bool
        The true instance masks of each image.
    detections : list of (scores (M_i,) float, masks (M_i, H, W) bool)
        Each image's detections.

    Returns
    -------
    dict
        ``AP`` (IoU 0.50:0.95), ``AP50``, ``AP75``, ``AR100`` (COCO's ``stats[0, 1, 2, 8]``), ``images``,
        ``instances``, ``detections``. No detection at all scores 0 (COCO's evaluator cannot load an empty result
        list; with no detection the recall, and so the AP, is 0).
    """
    import contextlib
    import io

    from pycocotools import mask as mask_utils
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    if len(ground_truth) != len(detections):
        raise ValueError(f"mask_ap: {len(ground_truth)} ground-truth images, {len(detections)} detection lists")

    def encode(m):
        return mask_utils.encode(np.asfortranarray(m.astype(np.uint8)))

    images, anns, results = [], [], []
    for i, (gt, (scores, masks)) in enumerate(zip(ground_truth, detections)):
        gt = np.asarray(gt, bool)
        h, w = gt.shape[1:]
        images.append({"id": i, "height": int(h), "width": int(w)})
        for m in gt:
            r = encode(m)
            anns.append({"id": len(anns) + 1, "image_id": i, "category_id": 1, "iscrowd": 0,
                         "area": float(mask_utils.area(r)), "bbox": mask_utils.toBbox(r).tolist(),
                         "segmentation": {"size": r["size"], "counts": r["counts"].decode("ascii")}})
        for s, m in zip(np.asarray(scores).reshape(-1), np.asarray(masks, bool)):
            r = encode(m)
            results.append({"image_id": i, "category_id": 1, "score": float(s),
                            "segmentation": {"size": r["size"], "counts": r["counts"].decode("ascii")}})
    counts = {"images": len(images), "instances": len(anns), "detections": len(results)}
    if not results or not anns:
        return {"AP": 0.0, "AP50": 0.0, "AP75": 0.0, "AR100": 0.0, **counts}
    with contextlib.redirect_stdout(io.StringIO()):  # COCO's tools print their progress
        coco = COCO()
        coco.dataset = {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "object"}]}
        coco.createIndex()
        ev = COCOeval(coco, coco.loadRes(results), iouType="segm")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    s = [max(float(v), 0.0) for v in ev.stats]  # -1 marks "no such instances" in an area range
    return {"AP": s[0], "AP50": s[1], "AP75": s[2], "AR100": s[8], **counts}


# --- training data ------------------------------------------------------------------------------------------------


@dataclass
class DetectorImage:
    """One training or evaluation image: ``rgb`` path, ``masks`` paths (visible masks, one per instance),
    ``scene`` (its scene folder), ``im_id``."""

    rgb: Path
    masks: list
    scene: Path
    im_id: int

    def load(self) -> tuple[np.ndarray, np.ndarray]:
        """(rgb (H, W, 3) uint8, masks (N, H, W) bool) with slivers under ``MIN_INSTANCE_PIXELS`` dropped."""
        import cv2

        img = cv2.imread(str(self.rgb), cv2.IMREAD_COLOR)
        if img is None:
            raise DetectorError(f"{self.rgb}: missing or unreadable image")
        masks = []
        for p in self.masks:
            m = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            if m is None or m.shape[:2] != img.shape[:2]:
                raise DetectorError(f"{p}: missing, unreadable or not the size of {self.rgb.name}")
            m = (m if m.ndim == 2 else m[..., 0]) > 127
            if m.sum() >= MIN_INSTANCE_PIXELS:
                masks.append(m)
        h, w = img.shape[:2]
        return img[..., ::-1].copy(), np.array(masks, bool).reshape(-1, h, w)


def find_scenes(roots) -> list[Path]:
    """Scene folders (holding ``scene_camera.json``) of each root: a scene folder, or a folder ``xsection scenes``
    wrote (``<split>/<scene>/``), sorted."""
    scenes = []
    for root in roots:
        root = Path(root)
        if (root / bop.SCENE_CAMERA).is_file():
            scenes.append(root)
            continue
        found = sorted(p.parent for p in root.glob(f"*/*/{bop.SCENE_CAMERA}"))
        if not found:
            raise DetectorError(f"{root}: no BOP scene ({bop.SCENE_CAMERA} in it or in <split>/<scene>/ below it); "
                                "render some with xsection scenes")
        scenes.extend(found)
    return scenes


def scene_images(scene: Path) -> list[DetectorImage]:
    """The images of a BOP scene folder with their visible masks (``mask_visib/<im>_<k>.png`` per gt entry)."""
    images = []
    for im in bop.read_scene(scene):
        rgb = scene / bop.RGB_DIR / bop.image_name(im.im_id)
        masks = [scene / bop.MASK_VISIB_DIR / bop.mask_name(im.im_id, k) for k in range(len(im.obj_ids))]
        images.append(DetectorImage(rgb, masks, scene, im.im_id))
    return images


def split_scenes(scenes: list, val_fraction: float, seed: int) -> tuple[list, list]:
    """(train, held-out) scene lists: ``ceil(val_fraction * n)`` whole scenes held out (at least one, and at least
    one left to train on), drawn with ``seed``."""
    if len(scenes) < 2:
        raise DetectorError(f"{len(scenes)} scene(s): need at least 2 (one to train on, one held out); render more "
                            "with xsection scenes (scenes.num_scenes)")
    n_val = min(max(1, math.ceil(val_fraction * len(scenes))), len(scenes) - 1)
    order = np.random.default_rng(seed).permutation(len(scenes))
    val = {int(i) for i in order[:n_val]}
    return [s for i, s in enumerate(scenes) if i not in val], [s for i, s in enumerate(scenes) if i in val]


# --- training -----------------------------------------------------------------------------------------------------


@dataclass
class DetectorTrainConfig:
    """``xsection train-detector`` settings (the flags' defaults)."""

    max_steps: int = 200
    batch_size: int = 2
    image_size: int = 240  # the transform's shorter side, px
    lr: float = 0.01
    val_fraction: float = 0.25
    seed: int = 0
    score_threshold: float = 0.05  # detections kept for AP (COCO scores the whole ranked list)
    device: str = "cpu"
    threads: int | None = None

    def check(self) -> None:
        """Raise DetectorError for a non-positive size, count or rate, or a held-out share outside (0, 1)."""
        for name in ("max_steps", "batch_size", "image_size"):
            v = getattr(self, name)
            if not isinstance(v, int) or v <= 0:
                raise DetectorError(f"--{name.replace('_', '-')} {v}: must be a positive integer")
        if not self.lr > 0:
            raise DetectorError(f"--lr {self.lr}: must be positive")
        if not 0 < self.val_fraction < 1:
            raise DetectorError(f"--val-fraction {self.val_fraction}: must lie strictly between 0 and 1")


def _targets(masks: np.ndarray, device) -> dict:
    m = torch.from_numpy(masks.astype(np.uint8))
    boxes = []
    for mk in masks:
        ys, xs = np.nonzero(mk)
        boxes.append([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])  # pixel edges: a 1-px mask is 1 px wide
    return {"boxes": torch.tensor(boxes, dtype=torch.float32).reshape(-1, 4).to(device),
            "labels": torch.ones(len(masks), dtype=torch.int64, device=device), "masks": m.to(device)}


def evaluate_detector(model, images: list, device="cpu", score_threshold: float = 0.05,
                      progress: bool = True) -> dict:
    """:func:`mask_ap` of ``model`` (eval mode, class-agnostic) on ``images`` (:class:`DetectorImage`)."""
    from tqdm import tqdm

    model.eval()
    gts, dets = [], []
    with torch.no_grad():
        for im in tqdm(images, unit="image", desc="held-out AP", disable=not progress, file=sys.stderr):
            rgb, masks = im.load()
            out = model([_to_tensor(rgb, device)])[0]
            keep = out["scores"] > score_threshold
            gts.append(masks)
            dets.append((out["scores"][keep].cpu().numpy(), (out["masks"][keep, 0] > 0.5).cpu().numpy()))
    return mask_ap(gts, dets)


def train_detector(roots, out: Path, config: DetectorTrainConfig | None = None, init_from: Path | None = None,
                   progress: bool = True) -> dict:
    """Fine-tune Mask R-CNN class-agnostic on BOP scene renders; write the weights file ``out``; return its
    report (also written to ``out`` with suffix ``.json``).

    Parameters
    ----------
    roots : list of Path
        Folders ``xsection scenes`` wrote, or scene folders.
    out : Path
        The weights file (:data:`FORMAT`), loadable by :func:`load_detector`; written atomically.
    config : DetectorTrainConfig
    init_from : Path or None
        Weights to start from (torchvision's COCO file or another of these); the class head is replaced when its
        classes differ. None: from scratch (random initialisation).
    """
    from tqdm import tqdm

    config = config or DetectorTrainConfig()
    config.check()
    if config.threads:
        torch.set_num_threads(config.threads)
    device = torch.device(config.device)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    train_scenes, val_scenes = split_scenes(find_scenes(roots), config.val_fraction, config.seed)
    train_images = [im for s in train_scenes for im in scene_images(s)]
    val_images = [im for s in val_scenes for im in scene_images(s)]
    min_size, max_size = config.image_size, math.ceil(config.image_size * 4 / 3)
    model = build_model(2, min_size, max_size, **SCENE_HEADS)
    if init_from is not None:
        state, _ = read_weights(Path(init_from))
        same_classes = _num_classes(state, Path(init_from)) == 2
        check_state(model, state, Path(init_from), skip=() if same_classes else CLASS_HEAD)
        if not same_classes:
            state = {k: v for k, v in state.items() if not k.startswith(CLASS_HEAD)}
        model.load_state_dict(state, strict=same_classes)
    model.to(device).train()
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.SGD(params, lr=config.lr, momentum=0.9, weight_decay=1e-4)
    warmup = max(1, min(50, config.max_steps // 5))  # a linear warm-up keeps the first large-loss steps stable
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: min(1.0, (s + 1) / warmup))
    empty: set[int] = set()  # images whose instances are all slivers: nothing to learn from
    t0 = time.perf_counter()
    losses = []
    bar = tqdm(range(config.max_steps), unit="step", desc="train-detector", disable=not progress, file=sys.stderr)
    for _ in bar:
        batch_images, batch_targets = [], []
        while len(batch_images) < config.batch_size:
            if len(empty) == len(train_images):
                raise DetectorError(f"{', '.join(str(s) for s in train_scenes)}: no training image has a visible "
                                    f"instance of {MIN_INSTANCE_PIXELS} px or more")
            k = int(rng.integers(len(train_images)))
            if k in empty:
                continue
            rgb, masks = train_images[k].load()  # read per step: a PNG read costs little beside the step
            if not len(masks):
                empty.add(k)
                continue
            if rng.random() < 0.5:  # horizontal flip: the renders' objects have no handedness
                rgb, masks = rgb[:, ::-1].copy(), masks[:, :, ::-1].copy()
            batch_images.append(_to_tensor(rgb, device))
            batch_targets.append(_targets(masks, device))
        loss_dict = model(batch_images, batch_targets)
        loss = sum(loss_dict.values())
        if not torch.isfinite(loss):
            raise DetectorError(f"train-detector: the loss became {float(loss)} at step {len(losses)}; lower --lr")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
        losses.append(float(loss.detach()))
        bar.set_postfix(loss=f"{np.mean(losses[-10:]):.3f}")
    train_s = time.perf_counter() - t0
    window = max(1, min(10, len(losses) // 4))  # mean loss over the first and the last steps, never overlapping
    t0 = time.perf_counter()
    metrics = evaluate_detector(model, val_images, device, config.score_threshold, progress)
    report = {"weights": str(out), "metrics": metrics, "eval_s": time.perf_counter() - t0, "train_s": train_s,
              "steps": config.max_steps, "loss_window": window, "loss_start": float(np.mean(losses[:window])),
              "loss_end": float(np.mean(losses[-window:])), "train_scenes": [str(s) for s in train_scenes],
              "held_out_scenes": [str(s) for s in val_scenes], "train_images": len(train_images),
              "held_out_images": len(val_images), "init_from": None if init_from is None else str(init_from),
              "settings": {k: getattr(config, k) for k in config.__dataclass_fields__}}
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": FORMAT, "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
               "num_classes": 2, "min_size": min_size, "max_size": max_size, "heads": dict(SCENE_HEADS),
               "report_json": json.dumps(report)}
    with atomic_write(out) as tmp:
        torch.save(payload, tmp)
    with atomic_write(out.with_suffix(".json")) as tmp:
        tmp.write_text(json.dumps(report, indent=2) + "\n")
    return report


# --- command line -------------------------------------------------------------------------------------------------


def train_detector_add_arguments(p: argparse.ArgumentParser) -> None:
    """Flags of ``xsection train-detector``."""
    d = DetectorTrainConfig()
    p.description = ("Fine-tune Mask R-CNN (maskrcnn_resnet50_fpn_v2) class-agnostic (background / object) on BOP "
                     "scenes rendered by xsection scenes; hold whole scenes out and report mask AP (COCO, segm) on "
                     "their images. Writes a weights file for xsection reconstruct --masks maskrcnn "
                     "--detector-weights, and its report beside it (.json).")
    p.add_argument("scenes", nargs="+", help="folders xsection scenes wrote (or single BOP scene folders)")
    p.add_argument("--out", required=True, help="weights file to write (e.g. detector.pt)")
    p.add_argument("--init-from", metavar="PTH", help=f"start from these weights (torchvision's COCO file "
                   f"{COCO_WEIGHTS_FILE}, or a file of this command); the class head is replaced (default: "
                   "random initialisation)")
    p.add_argument("--max-steps", type=int, default=d.max_steps, help=f"optimiser steps (default {d.max_steps})")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help=f"images per step (default {d.batch_size})")
    p.add_argument("--image-size", type=int, default=d.image_size, help="shorter image side the model scales to, "
                   f"px (default {d.image_size}; the longer side at most 4/3 of it)")
    p.add_argument("--lr", type=float, default=d.lr, help=f"SGD learning rate (default {d.lr})")
    p.add_argument("--val-fraction", type=float, default=d.val_fraction, help="share of scenes held out (default "
                   f"{d.val_fraction}; at least one scene)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--device", default=d.device, help="cpu or cuda (default cpu)")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--quiet", action="store_true")


def train_detector_run(args) -> int:
    """Run ``xsection train-detector`` with parsed ``args``; prints the held-out mask AP."""
    config = DetectorTrainConfig(max_steps=args.max_steps, batch_size=args.batch_size, image_size=args.image_size,
                                 lr=args.lr, val_fraction=args.val_fraction, seed=args.seed, device=args.device,
                                 threads=args.threads)
    report = train_detector([Path(s) for s in args.scenes], Path(args.out), config,
                            Path(args.init_from) if args.init_from else None, progress=not args.quiet)
    m = report["metrics"]
    print(f"wrote {args.out}: {report['steps']} steps in {report['train_s']:.0f} s; held-out mask AP {m['AP']:.3f}, "
          f"AP50 {m['AP50']:.3f}, AP75 {m['AP75']:.3f} on {m['images']} images ({m['instances']} instances)")
    return 0
