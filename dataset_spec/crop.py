"""4:3 object crops: the box, the resampling and its inverse (shared by the dataset writer and the predictor).

Boxes are ``(x0, y0, x1, y1)`` floats in full-frame **pixel-corner** coordinates: the frame is
``[0, 0, W, H]`` and the pixel whose centre is at integer ``(u, v)`` (``xsection_toolkit.dataset_spec.camera`` convention) covers
``[u, u + 1) x [v, v + 1)`` there. A crop of ``cw x ch`` pixels maps its pixel centre ``(a, b)`` to the
full-frame centre coordinates ``u = x0 + (a + 0.5) * (x1 - x0) / cw - 0.5`` (likewise ``v``).
"""

from __future__ import annotations

import cv2
import numpy as np

ASPECT = 4.0 / 3.0


def mask_box(mask: np.ndarray) -> tuple[float, float, float, float] | None:
    """Tight box of a (H, W) boolean mask in pixel-corner coordinates, or None if the mask is empty."""
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return None
    return float(cols[0]), float(rows[0]), float(cols[-1] + 1), float(rows[-1] + 1)


def expand_to_aspect(box, aspect: float = ASPECT, margin: float = 1.0) -> tuple[float, float, float, float]:
    """Grow ``box`` about its centre to ``width / height == aspect``, then scale both sides by ``margin``."""
    x0, y0, x1, y1 = box
    w, h = x1 - x0, y1 - y0
    if w / max(h, 1e-9) < aspect:
        w = h * aspect
    else:
        h = w / aspect
    w, h = w * margin, h * margin
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    return cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2


def crop_box_4x3(mask_or_box, margin: float = 1.0) -> tuple[float, float, float, float]:
    """The 4:3 crop box of an object given its (H, W) mask or its tight box."""
    box = mask_box(mask_or_box) if isinstance(mask_or_box, np.ndarray) and mask_or_box.ndim == 2 else mask_or_box
    if box is None:
        raise ValueError("empty mask: the object is not visible, there is nothing to crop")
    return expand_to_aspect(box, ASPECT, margin)


def crop_to_frame_matrix(box, size: tuple[int, int]) -> np.ndarray:
    """(2, 3) affine map from crop pixel centres to full-frame pixel centres (``size`` = (cw, ch))."""
    x0, y0, x1, y1 = box
    cw, ch = size
    sx, sy = (x1 - x0) / cw, (y1 - y0) / ch
    return np.array([[sx, 0.0, x0 + 0.5 * sx - 0.5], [0.0, sy, y0 + 0.5 * sy - 0.5]])


def crop_and_resize(image: np.ndarray, box, size: tuple[int, int], interpolation: str = "linear") -> np.ndarray:
    """Resample ``box`` of a full-frame image to ``size`` = (cw, ch); outside the frame is zero-padded.

    ``interpolation`` is ``"linear"`` (bilinear, as the paper resizes RGB, depth and thickness),
    ``"nearest"``, ``"mask"`` (bilinear coverage thresholded at 0.5, returned as uint8), or ``"depth"``:
    bilinear over valid (non-zero) pixels only, so a hole never blends into a fake near depth; a crop pixel
    whose taps are mostly holes stays 0.
    """
    M = crop_to_frame_matrix(box, size)
    if interpolation == "depth":
        valid = (image > 0).astype(np.float32)
        num = crop_and_resize(image.astype(np.float32) * valid, box, size, "linear")
        den = crop_and_resize(valid, box, size, "linear")
        return np.where(den >= 0.5, num / np.maximum(den, 1e-6), 0.0).astype(np.float32)
    flags = cv2.INTER_NEAREST if interpolation == "nearest" else cv2.INTER_LINEAR
    src = image.astype(np.float32) if interpolation == "mask" else image
    out = cv2.warpAffine(src, M, size, flags=flags | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if interpolation == "mask":
        return (out >= 0.5).astype(np.uint8)
    return out


def paste_back(crop: np.ndarray, box, frame_size: tuple[int, int], interpolation: str = "linear") -> np.ndarray:
    """Inverse of :func:`crop_and_resize`: resample a crop into a (H, W) frame (``frame_size`` = (W, H)); 0 outside."""
    ch, cw = crop.shape[:2]
    M = crop_to_frame_matrix(box, (cw, ch))
    flags = cv2.INTER_NEAREST if interpolation == "nearest" else cv2.INTER_LINEAR
    # warpAffine without WARP_INVERSE_MAP inverts M itself: frame pixel -> crop pixel.
    return cv2.warpAffine(crop, M, frame_size, flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def crop_intrinsics(K: np.ndarray, box, size: tuple[int, int]) -> np.ndarray:
    """(3, 3) intrinsics of the crop image (same integer-centre convention)."""
    M = crop_to_frame_matrix(box, size)
    sx, sy, ox, oy = M[0, 0], M[1, 1], M[0, 2], M[1, 2]
    Kc = np.array(K, dtype=np.float64)
    Kc[0, 0] /= sx
    Kc[1, 1] /= sy
    Kc[0, 2] = (K[0, 2] - ox) / sx
    Kc[1, 2] = (K[1, 2] - oy) / sy
    return Kc


def render_region(box, width: int, height: int, pad: int = 1) -> tuple[int, int, int, int] | None:
    """Integer pixel region covering ``box`` (+``pad`` px for bilinear taps), clipped to the frame."""
    x0, y0, x1, y1 = box
    r = (max(0, int(np.floor(x0)) - pad), max(0, int(np.floor(y0)) - pad),
         min(width, int(np.ceil(x1)) + pad), min(height, int(np.ceil(y1)) + pad))
    return r if r[2] > r[0] and r[3] > r[1] else None
