"""Full-frame thickness prediction: per-object 4:3 crops -> network -> pasted back into one (H, W) map.

For each object: its mask's bounding box is expanded to 4:3 with the dataset pipeline's own crop functions
(``xsection_toolkit.dataset_spec.crop``, the same margin as the training data: stored in the checkpoint), RGB, depth and mask are
cropped and resized to the crop size (``CROP_SIZE``) exactly as the shards were made (``crop_object``: RGB bilinear, depth per region and
hole-aware, mask by coverage), preprocessed with the training code path, and the predicted crop is mapped back
with the crop's inverse (``paste_back``, interpolating over the crop's mask only), restricted to the object's mask. Where masks overlap, the object whose median depth is nearer wins. Depth holes are inpainted (Telea) once on
the full frame before cropping (``inpaint=True``), each object's holes from its own depth and the rest from the
rest: inpainting after a bilinear resize would start from values already blended with the zeros of the holes.
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np
import torch

# The dataset pipeline's own crop and its inverse, so prediction crops exactly as the training data was cropped.
from xsection_toolkit.dataset_spec.crop import CROP_SIZE, crop_box_4x3, crop_object, paste_back
from xsection_toolkit.dataset_spec.files import atomic_write
from xsection_toolkit.dataset_spec.npz import read_npz
from xsection_toolkit.trainer.preprocess import base_inputs, inpaint_depth, is_scaled, pixel_size_m, preprocess


@torch.no_grad()
def predict_crops(model, depth: np.ndarray, mask: np.ndarray, rgb: np.ndarray | None = None, inpaint: bool = True,
                  device: str | torch.device | None = None, batch_size: int = 50, imagenet_norm: bool = False,
                  with_sigma: bool = False, pixel_size: np.ndarray | None = None):
    """Network thickness for (N, h, w) crops (depth float32 m, mask uint8, rgb (N, h, w, 3) uint8).

    ``pixel_size``: (N,) float32 metres per crop pixel (``preprocess.pixel_size_m``), needed by a model with a
    ``"+scale"`` input layout.

    Returns (N, h, w) float32 metres, clamped at 0; with ``with_sigma`` the pair (thickness, sigma), sigma the
    predicted standard deviation (N, h, w) float32 m, or None for a model without an uncertainty head.
    """
    device = torch.device(device) if device is not None else next(model.parameters()).device
    model.eval()
    out, sig = [], []
    for a in range(0, len(depth), batch_size):
        sl = slice(a, a + batch_size)
        x = preprocess(depth[sl], mask[sl], None if rgb is None else rgb[sl], inputs=model.inputs, inpaint=inpaint,
                       imagenet_norm=imagenet_norm, pixel_size=None if pixel_size is None else pixel_size[sl])
        with torch.autocast(device.type, dtype=torch.float16, enabled=device.type == "cuda"):
            xt = torch.from_numpy(x).to(device)
            # Any module mapping (N, C, h, w) to (N, 1, h, w) thickness works; XSectionNet.predict adds sigma.
            p, s = model.predict(xt) if hasattr(model, "predict") else (model(xt).clamp_min(0), None)
        out.append(p.float().cpu().numpy()[:, 0])
        if s is not None:
            sig.append(s.float().cpu().numpy()[:, 0])
    empty = np.zeros((0, *depth.shape[1:]), np.float32)
    thickness = np.concatenate(out) if out else empty
    if not with_sigma:
        return thickness
    return thickness, (np.concatenate(sig) if sig else (empty if getattr(model, "uncertainty", None) else None))


@dataclass
class FramePrediction:
    """Per-frame result: ``thickness`` (H, W) float32 m (0 off objects), ``owner`` (H, W) int32 object id whose
    prediction a pixel holds (0 none), ``boxes`` id -> crop box (pixel-corner), ``crops`` id -> (h, w) prediction,
    ``sigma`` (H, W) float32 m predicted thickness std (0 off objects; None without an uncertainty head)."""

    thickness: np.ndarray
    owner: np.ndarray
    boxes: dict = field(default_factory=dict)
    crops: dict = field(default_factory=dict)
    sigma: np.ndarray | None = None


def predict_frame(model, rgb: np.ndarray | None, depth: np.ndarray, masks: Mapping[int, np.ndarray] | None = None,
                  boxes: Mapping[int, tuple] | None = None, inpaint: bool = True, crop_size: tuple[int, int] = CROP_SIZE,
                  min_pixels: int = 20, device=None, imagenet_norm: bool = False, margin: float = 1.0,
                  amodal_masks: Mapping[int, np.ndarray] | None = None, K: np.ndarray | None = None
                  ) -> FramePrediction:
    """Thickness for every object of one RGB-D frame.

    Parameters
    ----------
    model : :class:`XSectionNet` (eval mode)
    rgb : (H, W, 3) uint8, needed for an ``rgbd`` model
    depth : (H, W) float32 metres, 0 = missing
    masks : id -> (H, W) bool instance masks (ids > 0)
    boxes : id -> (x0, y0, x1, y1) pixel-corner boxes; used for the crop instead of the mask's own box; with no
        ``masks`` the box itself serves as the silhouette (with a warning: the network was trained on silhouettes)
    inpaint : Telea-inpaint depth holes on the full frame first
    crop_size : (width, height) of the network input
    min_pixels : objects with fewer mask pixels are skipped
    margin : crop box growth factor of ``xsection_toolkit.dataset_spec.crop.crop_box_4x3``; use the training data's
        (``checkpoint["crop_margin"]``)
    amodal_masks : id -> (H, W) bool whole (unoccluded) silhouettes, required by a model trained with
        ``--mask-input amodal`` (``model.mask_input``): they are its silhouette input and crop box, while the
        visible ``masks`` still decide where the prediction is pasted
    K : (3, 3) float64 intrinsics of the frame, required by a model with a ``"+scale"`` input layout (the pixel
        size of each crop comes from its box and K)

    Returns
    -------
    :class:`FramePrediction`
    """
    depth = np.asarray(depth, dtype=np.float32)
    H, W = depth.shape
    if masks is None:
        if not boxes:
            raise ValueError("predict_frame: give instance masks or boxes")
        warnings.warn("predict_frame: no masks given, using each box as the object's silhouette", stacklevel=2)
        masks = {}
        for i, (x0, y0, x1, y1) in boxes.items():
            m = np.zeros((H, W), bool)
            m[max(int(round(y0)), 0):int(round(y1)), max(int(round(x0)), 0):int(round(x1))] = True
            masks[i] = m
    mask_input = getattr(model, "mask_input", "visible")
    if mask_input == "amodal" and amodal_masks is None:
        raise ValueError("predict_frame: the model was trained on amodal silhouettes (--mask-input amodal); give "
                         "amodal_masks (the render's 'amodal' pass); visible masks would be a different input")
    if is_scaled(getattr(model, "inputs", "ds")) and K is None:
        raise ValueError(f"predict_frame: the model's inputs {model.inputs!r} are scale-free; give the frame's "
                         f"intrinsics K (each crop's pixel size comes from its box and K)")
    # Each object's holes from its own pixels, the rest from the rest (preprocess.inpaint_depth); shapes are
    # checked below, where a wrong one is an error.
    labels = np.zeros((H, W), np.int64)
    for n, m in enumerate(masks.values(), 1):
        if np.shape(m) == (H, W):
            labels[np.asarray(m, bool)] = n
    filled = inpaint_depth(depth, labels) if inpaint else depth
    ids, crops_d, crops_m, crops_in, crops_c, crop_boxes, keys = [], [], [], [], [], {}, []
    for i, m in masks.items():
        m = np.asarray(m, bool)
        if m.shape != (H, W):
            raise ValueError(f"predict_frame: mask {i} has shape {m.shape}, depth has {(H, W)}")
        if m.sum() < min_pixels:
            continue
        silhouette = m
        if mask_input == "amodal":
            if i not in amodal_masks:
                raise ValueError(f"predict_frame: no amodal mask for object {i} (have {sorted(amodal_masks)})")
            silhouette = np.asarray(amodal_masks[i], bool) | m
        box = crop_box_4x3(silhouette if boxes is None or i not in boxes else tuple(float(v) for v in boxes[i]), margin)
        crop_boxes[i] = tuple(float(v) for v in box)
        ids.append(i)
        c = crop_object(box, crop_size, m, rgb=None if rgb is None else np.asarray(rgb, np.uint8), depth=filled,
                        amodal=silhouette if silhouette is not m else None)
        crops_d.append(c["depth"])
        crops_m.append(c["mask"])
        if "amodal_mask" in c:
            crops_in.append(c["amodal_mask"])
        if rgb is not None:
            crops_c.append(c["rgb"])
        valid = m & (filled > 0)
        keys.append(float(np.median(filled[valid])) if valid.any() else math.inf)
    thickness, owner = np.zeros((H, W), np.float32), np.zeros((H, W), np.int32)
    sigma = np.zeros((H, W), np.float32) if getattr(model, "uncertainty", None) else None
    if not ids:
        return FramePrediction(thickness, owner, sigma=sigma)
    if base_inputs(model.inputs) == "rgbd" and rgb is None:
        raise ValueError("predict_frame: an rgbd model needs rgb")
    crop_d, crop_in = np.stack(crops_d), np.stack(crops_in or crops_m)
    px = (pixel_size_m(crop_d, crop_in, np.array([crop_boxes[i] for i in ids]), K, crop_size)
          if is_scaled(model.inputs) else None)
    pred, pred_sigma = predict_crops(model, crop_d, crop_in,
                                     np.stack(crops_c) if crops_c else None, inpaint=False, device=device,
                                     imagenet_norm=imagenet_norm, with_sigma=True, pixel_size=px)
    # Far to near, so nearer objects overwrite farther ones where masks overlap.
    for k in sorted(range(len(ids)), key=lambda k: -keys[k]):
        i = ids[k]
        values, (rs, cs) = paste_back(pred[k], crop_boxes[i], (H, W), crop_mask=crops_m[k])
        sel = np.asarray(masks[i], bool)[rs, cs] & np.isfinite(values)
        thickness[rs, cs][sel] = np.maximum(values[sel], 0)
        owner[rs, cs][sel] = i
        if sigma is not None:
            # Pasted with the same transform and the same pixel selection as the thickness.
            s_values, _ = paste_back(pred_sigma[k], crop_boxes[i], (H, W), crop_mask=crops_m[k])
            sigma[rs, cs][sel] = np.nan_to_num(np.maximum(s_values[sel], 0), nan=0.0)
    return FramePrediction(thickness, owner, crop_boxes, {i: pred[k] for k, i in enumerate(ids)}, sigma)



def load_frame(path: str | os.PathLike) -> dict:
    """A frame ``.npz`` in the render-scene output format: ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32 m,
    ``instance`` (H, W) int (0 = background), ``K`` (3, 3). Only ``depth`` and ``instance`` are required here."""
    data = read_npz(path, ("depth", "instance"), what="frame")
    if data["depth"].ndim != 2 or data["instance"].shape != data["depth"].shape:
        raise ValueError(f"{path}: field 'instance' {data['instance'].shape} must match 'depth' {data['depth'].shape} (H, W)")
    if "rgb" in data and data["rgb"].shape != (*data["depth"].shape, 3):
        raise ValueError(f"{path}: field 'rgb' has shape {data['rgb'].shape}, expected {(*data['depth'].shape, 3)}")
    return data


def amodal_masks_from_frame(frame: Mapping, ids=None) -> dict[int, np.ndarray] | None:
    """Id -> (H, W) bool whole silhouettes from a frame's ``amodal`` (N_objects, H, W) array (render-scene's
    ``amodal`` pass: object ``i`` has instance id ``i + 1``), or None if the frame has none."""
    if "amodal" not in frame:
        return None
    amodal = np.asarray(frame["amodal"])
    return {i + 1: amodal[i] > 0 for i in range(len(amodal)) if ids is None or i + 1 in ids}


def masks_from_instance(instance: np.ndarray, ids=None) -> dict[int, np.ndarray]:
    """Id -> (H, W) bool for each nonzero id of an instance image (or only ``ids``)."""
    present = [int(i) for i in np.unique(instance) if i != 0]
    return {i: instance == i for i in present if ids is None or i in ids}


def save_prediction(path: str | os.PathLike, pred: FramePrediction, K: np.ndarray | None = None) -> None:
    """Write ``thickness`` (H, W) float32 m, ``instance`` (H, W) int32 (owner), ``ids`` (M,) int32,
    ``boxes`` (M, 4) float64, ``K`` (3, 3) (if known) and ``thickness_sigma`` (H, W) float32 m (models with an
    uncertainty head) to an ``.npz``, atomically."""
    path = Path(path)
    ids = np.array(sorted(pred.boxes), np.int32)
    arrays = {"thickness": pred.thickness, "instance": pred.owner, "ids": ids,
              "boxes": np.array([pred.boxes[i] for i in ids], np.float64).reshape(-1, 4)}
    if K is not None:
        arrays["K"] = np.asarray(K, np.float64)
    if pred.sigma is not None:
        arrays["thickness_sigma"] = pred.sigma.astype(np.float32)
    with atomic_write(path) as tmp, open(tmp, "wb") as fh:  # a file object: savez keeps the name as it is
        np.savez_compressed(fh, **arrays)
