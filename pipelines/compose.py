"""Compositing a rendered object over a real (or procedural) RGB-D background frame.

- RGB: alpha-over with the renderer's straight alpha, ``out = a * obj + (1 - a) * bg`` in sRGB values, which is
  how an RGBA PNG would be composited by any image tool; in the full frame, or in the crop when the object was
  rendered on the crop's own pixel grid (``render.rgb_grid: crop``).
- Depth: the object must sit in front of the background. Where the background under the object's 4:3
  crop box is nearer than ``object's far side + min_gap_m``, the **whole background depth is shifted back**
  by the difference (a constant offset keeps the background's own shape); then object pixels take the
  object's depth (hard silhouette edges, no blending of depth). Missing background depth stays 0.
- Silhouette and thickness are the renderer's, untouched.
- Optional sensor-like corruption of the composited depth: noise growing with z^2 and holes along the
  object's silhouette edge. Published sensor models (config ``sensor``: Kinect v1, D435, Azure Kinect) are
  ``pipelines/sensors.py``'s, applied after it.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy import ndimage

from xsection_toolkit.dataset_spec import crop


def fit_background(rgb: np.ndarray, depth_m: np.ndarray, width: int, height: int, allow_upscale: bool = False,
                   where: str = "background") -> tuple[np.ndarray, np.ndarray]:
    """Resize a background frame to the render size (bilinear RGB, nearest depth so holes stay holes).

    A frame smaller than the render in either direction is a ``ValueError`` naming ``where`` and both sizes
    unless ``allow_upscale`` (config ``background.resize: true``): enlarging invents detail and depth.
    """
    h0, w0 = rgb.shape[:2]
    if (w0 < width or h0 < height) and not allow_upscale:
        raise ValueError(f"{where}: background frame is {w0}x{h0}, smaller than the {width}x{height} camera image; "
                         f"use backgrounds of at least the image size, or set background.resize: true to enlarge it")
    if rgb.shape[:2] != (height, width):
        rgb = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_LINEAR)
        depth_m = cv2.resize(depth_m, (width, height), interpolation=cv2.INTER_NEAREST)
    return rgb, depth_m.astype(np.float32)


def composite(obj_rgb: np.ndarray, alpha: np.ndarray, obj_depth: np.ndarray, silhouette: np.ndarray,
              bg_rgb: np.ndarray, bg_depth: np.ndarray, region=None, min_gap_m: float = 0.05
              ) -> tuple[np.ndarray, np.ndarray, float]:
    """Composite full-frame arrays; returns (rgb (H,W,3) uint8, depth (H,W) float32 m, background shift in m).

    ``region`` (x0, y0, x1, y1) limits the check for a nearer background to where the crop will be taken.
    """
    # Where alpha is 0 the blend gives the background exactly: blend only the rectangle the object covers (a
    # crop region's render is a small part of the frame, and the full-frame blend cost 30 ms).
    rgb = bg_rgb.copy()
    rows, cols = np.flatnonzero(alpha.any(axis=1)), np.flatnonzero(alpha.any(axis=0))
    if rows.size:
        y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
        a = alpha[y0:y1, x0:x1, None].astype(np.float32)
        rgb[y0:y1, x0:x1] = np.clip(a * obj_rgb[y0:y1, x0:x1].astype(np.float32)
                                    + (1 - a) * bg_rgb[y0:y1, x0:x1].astype(np.float32) + 0.5, 0, 255).astype(np.uint8)
    depth, shift = composite_depth(obj_depth, silhouette, bg_depth, region, min_gap_m)
    return rgb, depth, shift


def composite_depth(obj_depth: np.ndarray, silhouette: np.ndarray, bg_depth: np.ndarray, region=None,
                    min_gap_m: float = 0.05) -> tuple[np.ndarray, float]:
    """The depth half of :func:`composite`: (depth (H, W) float32 m, background shift in m)."""
    shift = 0.0
    if silhouette.any():
        far = float(obj_depth[silhouette].max())
        h, w = bg_depth.shape
        x0, y0, x1, y1 = region or (0, 0, w, h)
        x0, y0 = max(0, int(np.floor(x0))), max(0, int(np.floor(y0)))
        x1, y1 = min(w, int(np.ceil(x1))), min(h, int(np.ceil(y1)))
        under = bg_depth[y0:y1, x0:x1]
        valid = under[under > 0]
        if valid.size:
            shift = max(0.0, far + min_gap_m - float(valid.min()))
    depth = np.where(bg_depth > 0, bg_depth + shift, 0.0).astype(np.float32)
    depth[silhouette] = obj_depth[silhouette]
    return depth, shift


def composite_rgb_crop(obj_rgb: np.ndarray, alpha: np.ndarray, bg_rgb: np.ndarray, box, size: tuple[int, int]
                       ) -> np.ndarray:
    """RGB of an object crop rendered on the crop's own grid, over the background's crop.

    obj_rgb : (ch, cw, 3) uint8 straight-alpha sRGB and alpha : (ch, cw) float32, on the grid of
    ``dataset_spec.crop.crop_grid_camera``; bg_rgb : (H, W, 3) uint8 full frame, resampled into the crop as
    every crop is (bilinear). Crop pixels past the frame edge stay black like a frame-grid crop's: the object
    there is weighted by how much of the pixel lies inside the frame. Returns (ch, cw, 3) uint8.
    """
    h, w = bg_rgb.shape[:2]
    bg = crop.crop_and_resize(bg_rgb.astype(np.float32), box, size, "linear")
    a = alpha[..., None].astype(np.float32)
    inside = crop.inside_frame(box, size, w, h)[..., None]
    return np.clip(a * inside * obj_rgb.astype(np.float32) + (1 - a) * bg + 0.5, 0, 255).astype(np.uint8)


def corrupt_depth(depth: np.ndarray, silhouette: np.ndarray, rng: np.random.Generator,
                  noise_at_1m: float = 0.0, hole_fraction: float = 0.0) -> np.ndarray:
    """Kinect-like corruption: N(0, noise_at_1m * z^2) noise and holes on a fraction of silhouette-edge pixels."""
    out = depth.copy()
    valid = out > 0
    if noise_at_1m > 0:
        out[valid] += (rng.normal(size=valid.sum()) * noise_at_1m * out[valid] ** 2).astype(np.float32)
    if hole_fraction > 0:
        edge = silhouette & ~ndimage.binary_erosion(silhouette, iterations=2)
        drop = edge & (rng.random(out.shape) < hole_fraction)
        out[ndimage.binary_dilation(drop, iterations=1) & silhouette] = 0.0
    return np.maximum(out, 0.0)
