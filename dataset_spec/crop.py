"""4:3 object crops: the box, the resampling and its inverse (shared by the dataset writer and the predictor).

The crop rule (every pipeline and the predictor's paste-back follow it): the mask is bilinear coverage >= 0.5;
thickness is resampled over object pixels only and is exactly 0 where the mask is 0; depth is resampled per
region (object pixels from object pixels, background from background, holes never blended in), so no crop
pixel takes a depth between the object's and the background's that neither has; RGB is plain bilinear (or
rendered on the crop's own pixels, :func:`crop_grid_camera`, where the box is larger than the crop). The
amodal mask follows the mask's rule; solid intervals (layers) follow the depth rule, layer by layer.

Boxes are ``(x0, y0, x1, y1)`` floats in full-frame **pixel-corner** coordinates: the frame is
``[0, 0, W, H]`` and the pixel whose centre is at integer ``(u, v)`` (``xsection_toolkit.dataset_spec.camera`` convention) covers
``[u, u + 1) x [v, v + 1)`` there. A crop of ``cw x ch`` pixels maps its pixel centre ``(a, b)`` to the
full-frame centre coordinates ``u = x0 + (a + 0.5) * (x1 - x0) / cw - 0.5`` (likewise ``v``).
"""

from __future__ import annotations

import cv2
import numpy as np

ASPECT = 4.0 / 3.0
#: The crop every dataset stores and the network reads by default: (width, height) in pixels, 4:3 like the box.
#: Sizes are (width, height) everywhere in the toolkit, as OpenCV takes them; arrays are (height, width).
CROP_SIZE = (128, 96)
#: The X-Section network halves its input five times (a ResNet encoder) and doubles it back five times, so it
#: runs on sides that are multiples of this; crops of any other size are padded up to them
#: (:func:`network_padding`), so the network takes every crop size a dataset writes.
NETWORK_STRIDE = 32


def network_padding(size: tuple[int, int]) -> tuple[int, int, int, int]:
    """``(left, right, top, bottom)`` pixels that bring a crop of ``size`` = (w, h) to multiples of
    :data:`NETWORK_STRIDE`, split as evenly as possible (all 0 for the default crop)."""
    w, h = (int(v) for v in size)
    if w < 1 or h < 1:
        raise ValueError(f"crop size {w}x{h}: both sides must be at least 1 pixel")
    pw, ph = -w % NETWORK_STRIDE, -h % NETWORK_STRIDE
    return pw // 2, pw - pw // 2, ph // 2, ph - ph // 2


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


def frame_to_crop_matrix(box, size: tuple[int, int]) -> np.ndarray:
    """(2, 3) affine from full-frame pixel centres ``(u, v)`` to crop pixel centres ``(a, b)``: the inverse of
    :func:`crop_to_frame_matrix`, ``a = (u + 0.5 - x0) / sx - 0.5`` with ``sx = (x1 - x0) / cw``."""
    x0, y0, x1, y1 = (float(v) for v in box)
    sx, sy = (x1 - x0) / size[0], (y1 - y0) / size[1]
    return np.array([[1 / sx, 0, (0.5 - x0) / sx - 0.5], [0, 1 / sy, (0.5 - y0) / sy - 0.5]], dtype=np.float64)


def paste_back(crop_map: np.ndarray, box, frame_shape: tuple[int, int], crop_mask: np.ndarray | None = None
               ) -> tuple[np.ndarray, tuple[slice, slice]]:
    """Inverse of the crop: resample a crop-space map onto the frame pixels its box covers (bilinear).

    Parameters
    ----------
    crop_map : (ch, cw) float32 values in crop space (e.g. predicted thickness, metres)
    box : (x0, y0, x1, y1) pixel-corner crop box in the frame
    frame_shape : (H, W) of the frame
    crop_mask : optional (ch, cw) silhouette in crop space; interpolation then uses only its pixels (the crop
        rule: object values come from object pixels), falling back to the nearest crop pixel where none is near

    Returns
    -------
    values : (Hw, Ww) float32 for the frame window ``window``; frame pixels whose centre lies outside the box are NaN
    window : (rows, cols) slices of the frame that ``values`` covers (empty if the box misses the frame)
    """
    x0, y0, x1, y1 = (float(v) for v in box)
    H, W = frame_shape
    ua, ub = max(int(np.floor(x0)), 0), min(int(np.ceil(x1)), W)
    va, vb = max(int(np.floor(y0)), 0), min(int(np.ceil(y1)), H)
    window = (slice(va, max(vb, va)), slice(ua, max(ub, ua)))
    if ub <= ua or vb <= va:
        return np.zeros((0, 0), np.float32), window
    h, w = crop_map.shape
    M = frame_to_crop_matrix(box, (w, h))
    M[:, 2] += M[:, :2] @ np.array([ua, va], dtype=np.float64)  # window pixel (0, 0) is frame pixel (ua, va)
    size = (ub - ua, vb - va)

    def warp(img, interp):
        return cv2.warpAffine(np.ascontiguousarray(img, dtype=np.float32), M, size,
                              flags=interp | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)

    if crop_mask is None:
        values = warp(crop_map, cv2.INTER_LINEAR)
    else:
        cm = np.asarray(crop_mask, dtype=np.float32)
        num, den = warp(crop_map * cm, cv2.INTER_LINEAR), warp(cm, cv2.INTER_LINEAR)
        values = np.where(den > 1e-3, num / np.maximum(den, 1e-3), warp(crop_map, cv2.INTER_NEAREST))
    uu = np.arange(ua, ub) + 0.5
    vv = np.arange(va, vb) + 0.5
    inside = ((vv >= y0) & (vv < y1))[:, None] & ((uu >= x0) & (uu < x1))[None, :]
    return np.where(inside, values, np.nan).astype(np.float32), window


def resample_over(values: np.ndarray, region: np.ndarray, box, size: tuple[int, int],
                  min_weight: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear resample of ``values`` that uses only the pixels of ``region`` (normalised by their weight).

    values : (H, W) float; region : (H, W) bool. Returns ``(out, weight)``, both (ch, cw) float32: ``weight``
    is the bilinear weight of the region's taps (1 inside it, 0 away from it) and ``out`` the weighted mean of
    the region's values, 0 where ``weight <= min_weight``. No value from outside ``region`` ever enters.
    """
    r = np.asarray(region, dtype=np.float32)
    num = crop_and_resize(np.where(region, values, 0).astype(np.float32), box, size, "linear")
    den = crop_and_resize(r, box, size, "linear")
    ok = den > max(min_weight, 1e-6)
    return np.where(ok, num / np.maximum(den, 1e-6), 0.0).astype(np.float32), den


def crop_thickness(thickness: np.ndarray, silhouette: np.ndarray, box, size: tuple[int, int],
                   crop_mask: np.ndarray | None = None) -> np.ndarray:
    """(ch, cw) float32 m thickness crop that respects the silhouette.

    thickness : (H, W) float32 m full frame; silhouette : (H, W) bool of the object. Resampled over object
    pixels only, so edge pixels keep the object's thickness instead of blending with the zeros around it, and
    exactly 0 wherever the crop's mask (``crop_mask``, default :func:`crop_mask` of ``silhouette``) is 0.
    """
    m = crop_mask_of(silhouette, box, size) if crop_mask is None else crop_mask
    out, _ = resample_over(thickness, silhouette, box, size)
    return np.where(m > 0, out, 0.0).astype(np.float32)


def crop_depth(depth: np.ndarray, silhouette: np.ndarray, box, size: tuple[int, int],
               crop_mask: np.ndarray | None = None) -> np.ndarray:
    """(ch, cw) float32 m depth crop resampled per region: no pixel mixes the object's and the background's depth.

    depth : (H, W) float32 m, 0 = missing; silhouette : (H, W) bool of the object. Crop pixels inside the crop
    mask take the hole-aware bilinear mean of the object's valid pixels, the others that of the background's
    valid pixels; a crop pixel whose taps in its own region are mostly holes stays 0 (as in the
    ``"depth"`` mode of :func:`crop_and_resize`), so holes never blend into fake depths either.
    """
    m = crop_mask_of(silhouette, box, size) if crop_mask is None else crop_mask
    valid = depth > 0
    out = np.zeros(m.shape, np.float32)
    for region, sel in ((silhouette, m > 0), (~silhouette, m == 0)):
        mean, w_valid = resample_over(depth, region & valid, box, size)
        w_region = crop_and_resize(np.asarray(region, np.float32), box, size, "linear")
        keep = sel & (w_valid >= 0.5 * w_region) & (w_valid > 0)
        out[keep] = mean[keep]
    return out


def crop_layers(layers: np.ndarray, silhouette: np.ndarray, box, size: tuple[int, int],
                crop_mask: np.ndarray | None = None) -> np.ndarray:
    """(L, 2, ch, cw) float32 m crop of solid intervals, by the depth rule (no interval mixes with zeros).

    layers : (H, W, L, 2) float32 m full frame, ``(z_entry, z_exit)`` of the first L intervals along each ray,
    zeros after the last; silhouette : (H, W) bool of the object. Crop pixels inside the crop mask take each
    layer resampled over the object's pixels that have that layer, the others over the other pixels that have
    it; a layer whose taps in the region mostly lack it stays (0, 0), as a hole does in :func:`crop_depth`.
    Since a pixel with layer k + 1 has layer k, this keeps zeros after the last interval. Where resampling would
    make intervals cross (taps of different shapes), the crop pixel takes the full-frame stack nearest to it, so
    every crop pixel is an ordered stack of intervals.
    """
    layers = np.asarray(layers, np.float32)
    n_layers = layers.shape[2]
    m = crop_mask_of(silhouette, box, size) if crop_mask is None else crop_mask
    out = np.zeros((n_layers, 2, *m.shape), np.float32)
    silhouette = np.asarray(silhouette, bool)
    for region, sel in ((silhouette, m > 0), (~silhouette, m == 0)):
        w_region = crop_and_resize(region.astype(np.float32), box, size, "linear")
        for k in range(n_layers):
            has = region & (layers[..., k, 1] > 0)
            entry, w_has = resample_over(layers[..., k, 0], has, box, size)
            exit_, _ = resample_over(layers[..., k, 1], has, box, size)
            keep = sel & (w_has >= 0.5 * w_region) & (w_has > 0)
            out[k, 0][keep], out[k, 1][keep] = entry[keep], exit_[keep]
    ends = out.reshape(2 * n_layers, *m.shape)  # z_entry0, z_exit0, z_entry1, ... per pixel
    present = ends > 0
    crossed = (np.diff(ends, axis=0) < 0) & present[1:]
    bad = crossed.any(axis=0)
    if bad.any():
        nearest = np.stack([crop_and_resize(np.ascontiguousarray(layers[..., k, j]), box, size, "nearest")
                            for k in range(n_layers) for j in range(2)]).reshape(n_layers, 2, *m.shape)
        out[:, :, bad] = nearest[:, :, bad]
    return out


def crop_mask_of(silhouette: np.ndarray, box, size: tuple[int, int]) -> np.ndarray:
    """(ch, cw) uint8 crop mask of an (H, W) bool silhouette: bilinear coverage >= 0.5."""
    return crop_and_resize(np.asarray(silhouette, bool), box, size, "mask")


def crop_object(box, size: tuple[int, int], silhouette: np.ndarray, rgb: np.ndarray | None = None,
                depth: np.ndarray | None = None, thickness: np.ndarray | None = None,
                amodal: np.ndarray | None = None, layers: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The image fields of one object crop, by the one rule every pipeline (and prediction) uses.

    silhouette : (H, W) bool; rgb : (H, W, 3) uint8 (bilinear); depth : (H, W) float32 m (per region,
    :func:`crop_depth`); thickness : (H, W) float32 m (object pixels only, :func:`crop_thickness`);
    amodal : (H, W) bool unoccluded silhouette (the rule of the mask); layers : (H, W, L, 2) float32 m
    (:func:`crop_layers`). Returns ``mask`` (ch, cw) uint8 and those of ``rgb`` (ch, cw, 3) uint8, ``depth``,
    ``thickness`` (ch, cw) float32, ``amodal_mask`` (ch, cw) uint8 (``mask`` <= it) and ``layers``
    (L, 2, ch, cw) float32 that were given.
    """
    silhouette = np.asarray(silhouette, bool)
    out = {"mask": crop_mask_of(silhouette, box, size)}
    if rgb is not None:
        out["rgb"] = crop_and_resize(rgb, box, size, "linear")
    if depth is not None:
        out["depth"] = crop_depth(depth, silhouette, box, size, out["mask"])
    if thickness is not None:
        out["thickness"] = crop_thickness(thickness, silhouette, box, size, out["mask"])
    if amodal is not None:
        # Coverage is monotone: a visible silhouette inside the amodal one gives mask <= amodal_mask here too.
        out["amodal_mask"] = crop_mask_of(np.asarray(amodal, bool), box, size)
    if layers is not None:
        out["layers"] = crop_layers(layers, silhouette, box, size, out["mask"])
    return out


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


def crop_grid_camera(K: np.ndarray, width: int, height: int, box, size: tuple[int, int]
                     ) -> tuple[np.ndarray, tuple[int, int], tuple[int, int, int, int]]:
    """A camera whose pixel grid is the crop's, for rendering an image directly at crop resolution.

    The crop grid (``size`` = (cw, ch) pixels over ``box`` of the ``width`` x ``height`` frame of ``K``) is
    extended by whole crop pixels until it covers the frame, so the principal point lies inside it. Returns
    ``(K_grid (3, 3) float64, (grid_width, grid_height), crop)``: ``crop`` = (a0, b0, a0 + cw, b0 + ch) is where
    the crop's pixels lie in that grid; grid pixel (a0 + a, b0 + b) is crop pixel (a, b) of
    :func:`crop_object` exactly (the same centres, :func:`crop_intrinsics`).
    """
    x0, y0, x1, y1 = (float(v) for v in box)
    cw, ch = size
    sx, sy = (x1 - x0) / cw, (y1 - y0) / ch
    # The frame [0, W] x [0, H] in crop-pixel corner coordinates is [-x0 / sx, (W - x0) / sx] x (likewise).
    a_lo, a_hi = min(0, int(np.floor(-x0 / sx))), max(cw, int(np.ceil((width - x0) / sx)))
    b_lo, b_hi = min(0, int(np.floor(-y0 / sy))), max(ch, int(np.ceil((height - y0) / sy)))
    Kg = crop_intrinsics(K, box, size)
    Kg[0, 2] -= a_lo
    Kg[1, 2] -= b_lo
    return Kg, (a_hi - a_lo, b_hi - b_lo), (-a_lo, -b_lo, -a_lo + cw, -b_lo + ch)


def region_in_crop(region, box, size: tuple[int, int]) -> tuple[int, int, int, int] | None:
    """Integer crop pixels (a0, b0, a1, b1) covering a full-frame pixel ``region`` (x0, y0, x1, y1), clipped to
    the crop; None if they do not meet."""
    x0, y0, x1, y1 = (float(v) for v in box)
    sx, sy = (x1 - x0) / size[0], (y1 - y0) / size[1]
    r = (max(0, int(np.floor((region[0] - x0) / sx))), max(0, int(np.floor((region[1] - y0) / sy))),
         min(size[0], int(np.ceil((region[2] - x0) / sx))), min(size[1], int(np.ceil((region[3] - y0) / sy))))
    return r if r[2] > r[0] and r[3] > r[1] else None


def inside_frame(box, size: tuple[int, int], width: int, height: int) -> np.ndarray:
    """(ch, cw) float32 in [0, 1]: how much of each crop pixel's bilinear taps fall inside the frame (the weight
    :func:`crop_and_resize` gives a full-frame image, since it zero-pads outside)."""
    return crop_and_resize(np.ones((height, width), np.float32), box, size, "linear")
