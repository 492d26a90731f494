"""Network input from a crop: one code path for training, evaluation and prediction.

Depth is centred per region as in the paper ("subtract the mean of the object region and the mean of the
background to the corresponding pixels"): object pixels (mask) lose the mean depth of the object pixels, background
pixels the mean depth of the background pixels, so the network sees shape, not distance. Missing depth (0) is left
out of both means and reads as 0 after centring, i.e. as the mean of its region: a neutral value rather than a
cliff of minus several metres.

Real sensors leave holes; at test time (``inpaint=True``, the default on the eval and predict paths) they are
filled first with Telea's method (``cv2.inpaint``), as the paper does, each region from its own pixels (object
holes from the object's depth: :func:`inpaint_depth`). Training data is synthetic and has holes only where the
renderer's noise or sensor model adds them; training leaves them as they are unless its ``inpaint`` field is set
(holes then take the neutral value described above). A network trained on unfilled holes and evaluated on filled
ones sees a background it never saw in training, which costs accuracy, so the ``small-data`` preset trains on
inpainted crops (``BENCHMARKS.md``, "The 400-step recipe").

The centred depth is multiplied by ``DEPTH_SCALE`` = 10 / m (i.e. expressed in decimetres), so object-scale
relief of a few centimetres spans about +-1 like the silhouette and RGB channels, the usual conditioning for a
conv layer in front of an ImageNet encoder (in metres it spans about +-0.05). This is a choice of ours, not the
paper's; on the analytic toy set it made no measurable difference over 80 steps (a 14x vs 17x loss drop with
scale 10 vs 1, within run-to-run noise). The factor is saved in checkpoints and checked on load.

Channel layouts (``inputs``):

- ``"ds"``: depth + silhouette, 2 channels ``[centred depth (dm), mask (0/1)]``
- ``"rgbd"``: RGB + depth, 4 channels ``[r, g, b (0..1, or ImageNet-normalised), centred depth (dm)]``
- ``"ds+scale"``, ``"rgbd+scale"``: the same in crop-pixel units, plus a last channel holding the crop's pixel
  size. A crop is resized to the crop size whatever the object's distance and size, so in metres the network cannot
  tell a near small object from a far large one and must guess the absolute size; what it sees is shape. These
  layouts make the problem scale-free: the centred depth is divided by the metric size of one crop pixel at the
  object (``pixel_size_m``: mean object depth / focal length of the crop, from the crop box and K), so relief
  and thickness are both in crop pixels, and :class:`~xsection_toolkit.trainer.model.XSectionNet` multiplies its
  output back by that size (the last channel, in mm, constant over the crop). Both in units of
  ``SCALE_UNIT_PX`` pixels, so object relief spans about +-1 again. The depth channel is clipped at
  ``+-SCALE_DEPTH_CLIP`` units (160 crop pixels, more than a crop is wide): the background's relief in crop
  pixels reaches +-250 units at a depth edge (measured on the learning benchmark's set, against +-12 for the
  objects), and such inputs made the first training epochs diverge; past a crop's width it carries no shape.
"""

from __future__ import annotations

import cv2
import numpy as np

INPUTS = {"ds": 2, "rgbd": 4, "ds+scale": 3, "rgbd+scale": 5}
DEPTH_SCALE = 10.0  # network depth units per metre
SCALE_UNIT_PX = 10.0  # crop pixels per network unit of the "+scale" layouts
SCALE_DEPTH_CLIP = 16.0  # |centred depth| limit of the "+scale" layouts, in network units
OUTLIER_MADS = 5.0  # inpaint_depth: object depth this many robust sigmas from the object's median is a hole
OUTLIER_MIN_M = 0.05  # ... and at least this far (m): an object's own relief is never an outlier
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def num_channels(inputs: str) -> int:
    """Input channels of a layout name (``"ds"`` -> 2, ``"rgbd"`` -> 4)."""
    try:
        return INPUTS[inputs]
    except KeyError:
        raise ValueError(f"inputs must be one of {sorted(INPUTS)}, got {inputs!r}") from None


def base_inputs(inputs: str) -> str:
    """The image layout of ``inputs`` without the scale channel: ``"ds+scale"`` -> ``"ds"``."""
    num_channels(inputs)
    return inputs.removesuffix("+scale")


def is_scaled(inputs: str) -> bool:
    """Whether layout ``inputs`` is in crop-pixel units with a pixel-size channel (``"ds+scale"``, ...)."""
    return base_inputs(inputs) != inputs


def pixel_size_m(depth: np.ndarray, mask: np.ndarray, crop_boxes: np.ndarray, K: np.ndarray,
                 crop_size: tuple[int, int]) -> np.ndarray:
    """Metric size of one crop pixel at the object: mean object depth / the crop's focal length.

    Parameters
    ----------
    depth : (N, H, W) float32 metres of the crops, 0 = missing
    mask : (N, H, W) uint8/bool silhouettes (the mean is over their valid pixels; over all valid pixels of
        a crop whose silhouette has none)
    crop_boxes : (N, 4) float64 full-frame pixel-corner boxes the crops were cut from
    K : (N, 3, 3) or (3, 3) float64 full-frame intrinsics
    crop_size : (width, height) of the crops

    Returns
    -------
    size : (N,) float32 metres per crop pixel
    """
    from xsection_toolkit.dataset_spec.crop import crop_intrinsics

    depth = np.asarray(depth, np.float32)
    n = len(depth)
    Ks = np.broadcast_to(np.asarray(K, np.float64), (n, 3, 3))
    obj = np.asarray(mask).astype(bool) & (depth > 0)
    out = np.empty(n, np.float32)
    for i in range(n):
        sel = obj[i] if obj[i].any() else depth[i] > 0
        if not sel.any():
            raise ValueError(f"pixel_size_m: crop {i} has no valid depth; its pixel size is undefined")
        focal = crop_intrinsics(Ks[i], tuple(float(v) for v in crop_boxes[i]), crop_size)[0, 0]
        out[i] = float(depth[i][sel].mean(dtype=np.float64)) / focal
    return out


def inpaint_depth(depth: np.ndarray, mask: np.ndarray | None = None, radius: float = 5.0) -> np.ndarray:
    """Fill missing depth (0, NaN or negative) with Telea inpainting, each region from its own pixels.

    With ``mask``, holes on an object are filled from that object's depth only and holes off every object from
    the rest only: a sensor drops pixels mostly on and around an object (edge dropout, projector shadows, its
    near range), and filled from both sides such a hole takes the depth of the wall behind, metres away, which
    moves the object's mean and reads as a cliff to the network. Object pixels whose depth lies far from the
    object's (more than ``OUTLIER_MADS`` robust standard deviations, and at least ``OUTLIER_MIN_M``, from its
    median: the wall's depth that a sensor's lateral error or flying pixels put inside the silhouette) are
    filled as holes too. On Kinect v1 crops of the learning set, filling from both sides left filled object
    pixels a median 121 mm from the clean depth, each object from its own 17 mm.

    Parameters
    ----------
    depth : (H, W) float32 metres, 0 = missing
    mask : (H, W) bool/uint8 object silhouette, or an integer image of object ids (0 = no object), or None to
        fill every hole from all valid pixels
    radius : inpainting neighbourhood in pixels

    Returns
    -------
    filled : (H, W) float32 metres; a region without a valid pixel keeps its holes (0)
    """
    depth = np.nan_to_num(np.asarray(depth, dtype=np.float32), nan=0.0)
    holes = depth <= 0
    if mask is None:
        if not holes.any() or holes.all():
            return np.where(holes, 0.0, depth).astype(np.float32)
        return _telea(depth, holes, holes, radius)
    labels = np.asarray(mask)
    if labels.shape != depth.shape:
        raise ValueError(f"inpaint_depth: mask has shape {labels.shape}, depth has {depth.shape}")
    ids = np.unique(labels)  # bool, uint8 or integer ids alike: 0 (False) is the rest
    regions = [labels == k for k in ids]
    for region, k in zip(regions, ids):
        on_object = depth[region & ~holes]
        if k != 0 and on_object.size:
            median = np.median(on_object)
            spread = max(OUTLIER_MADS * 1.4826 * float(np.median(np.abs(on_object - median))), OUTLIER_MIN_M)
            holes = holes | (region & (np.abs(depth - median) > spread))
    out = np.where(holes, 0.0, depth).astype(np.float32)
    for region in regions:
        todo = holes & region
        if not todo.any() or not (region & ~holes).any():
            continue
        ys, xs = np.nonzero(region)  # the region's box (+ radius): what lies outside it cannot be a source
        pad = int(np.ceil(radius)) + 1
        y0, y1 = max(ys.min() - pad, 0), min(ys.max() + pad + 1, depth.shape[0])
        x0, x1 = max(xs.min() - pad, 0), min(xs.max() + pad + 1, depth.shape[1])
        win = (slice(y0, y1), slice(x0, x1))
        # Pixels of the other regions are marked unknown too, so only this region's valid pixels are sources.
        filled = _telea(depth[win], holes[win] | ~region[win], todo[win], radius)
        out[win] = np.where(todo[win], filled, out[win])
    return out


def _telea(depth: np.ndarray, unknown: np.ndarray, holes: np.ndarray, radius: float) -> np.ndarray:
    """``depth`` (h, w) float32 m with ``unknown`` pixels Telea-inpainted from the others; ``holes`` (a subset of
    ``unknown``) take the filled values, every other pixel keeps its own."""
    known = ~unknown
    if not known.any():
        return np.where(holes, 0.0, depth).astype(np.float32)
    # cv2.inpaint's float32 path returns garbage in opencv-python-headless 4.11 (measured: values of -1.5 and 4 m
    # inside a hole of a 1-2 m ramp); its uint16 path is correct, so inpaint a 16-bit copy scaled to the known
    # range (0.1 mm steps at 6.5 m) and keep the original values outside the holes.
    scale = 65000.0 / float(depth[known].max())
    fixed = np.round(np.where(known, depth, 0.0) * scale).astype(np.uint16)
    filled = cv2.inpaint(fixed, unknown.astype(np.uint8), radius, cv2.INPAINT_TELEA).astype(np.float32) / np.float32(scale)
    return np.where(holes, filled, depth).astype(np.float32)


def centre_depth(depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Subtract the object mean from object pixels and the background mean from background pixels.

    Parameters
    ----------
    depth : (..., H, W) float32 metres, 0 = missing (excluded from both means)
    mask : (..., H, W) bool or uint8 silhouette

    Returns
    -------
    centred : (..., H, W) float32 metres, 0 where depth is missing or a region has no valid pixel
    """
    depth = np.asarray(depth, dtype=np.float32)
    shape = depth.shape
    d = depth.reshape(-1, shape[-2] * shape[-1])
    obj = np.asarray(mask).reshape(d.shape).astype(bool)
    valid = d > 0
    # Missing pixels hold 0, so plain sums over a region are sums over its valid pixels. Row sums over a
    # contiguous axis use numpy's pairwise summation: float32 keeps ~1e-6 m on a crop-sized region at a few metres.
    sum_all, sum_obj = d.sum(axis=1), np.where(obj, d, 0).sum(axis=1)
    n_all, n_obj = valid.sum(axis=1), (obj & valid).sum(axis=1)
    mean_obj = sum_obj / np.maximum(n_obj, 1)
    mean_bg = (sum_all - sum_obj) / np.maximum(n_all - n_obj, 1)
    out = d - np.where(obj, mean_obj[:, None], mean_bg[:, None]).astype(np.float32)
    out *= valid
    return out.reshape(shape)


def preprocess(depth: np.ndarray, mask: np.ndarray, rgb: np.ndarray | None = None, inputs: str = "ds",
               inpaint: bool = False, imagenet_norm: bool = False, out: np.ndarray | None = None,
               pixel_size: np.ndarray | float | None = None) -> np.ndarray:
    """Stack the network input from crops; works on one crop or a batch.

    Parameters
    ----------
    depth : (H, W) or (N, H, W) float32 metres, 0 = missing
    mask : (H, W) or (N, H, W) uint8/bool silhouette
    rgb : (H, W, 3) or (N, H, W, 3) uint8, needed for ``inputs="rgbd"``
    inputs : ``"ds"`` (2 channels), ``"rgbd"`` (4) or their ``"+scale"`` layouts (one more)
    inpaint : fill depth holes with Telea inpainting first (test time)
    imagenet_norm : normalise RGB with the ImageNet mean/std instead of plain [0, 1]
    out : optional (N, C, H, W) float32 array to write into (batched input only)
    pixel_size : (N,) float32 or a float, metres per crop pixel (:func:`pixel_size_m`); required by, and only
        used with, the ``"+scale"`` layouts

    Returns
    -------
    x : (C, H, W) or (N, C, H, W) float32, contiguous; depth channel in ``1 / DEPTH_SCALE`` m units (``"+scale"``:
        in ``SCALE_UNIT_PX`` crop pixels, last channel the pixel size in mm)
    """
    base, scaled = base_inputs(inputs), is_scaled(inputs)
    if scaled and pixel_size is None:
        raise ValueError(f"preprocess: inputs {inputs!r} needs pixel_size (metres per crop pixel)")
    depth = np.asarray(depth, dtype=np.float32)
    batched = depth.ndim == 3
    if not batched:
        depth, mask = depth[None], np.asarray(mask)[None]
        rgb = None if rgb is None else np.asarray(rgb)[None]
    if inpaint:
        depth = np.stack([inpaint_depth(d, m) for d, m in zip(depth, np.asarray(mask))])
    n, h, w = depth.shape
    x = np.empty((n, num_channels(inputs), h, w), np.float32) if out is None else out
    if x.shape != (n, num_channels(inputs), h, w) or x.dtype != np.float32:
        raise ValueError(f"preprocess: out has shape {x.shape} {x.dtype}, needs {(n, num_channels(inputs), h, w)} float32")
    d = x[:, 0] if base == "ds" else x[:, 3]
    if scaled:
        px = np.broadcast_to(np.asarray(pixel_size, np.float32).reshape(-1), (n,))
        if not (np.isfinite(px).all() and (px > 0).all()):
            raise ValueError(f"preprocess: pixel_size must be finite and > 0, got {px}")
        np.divide(centre_depth(depth, mask), (px * np.float32(SCALE_UNIT_PX))[:, None, None], out=d)
        np.clip(d, -SCALE_DEPTH_CLIP, SCALE_DEPTH_CLIP, out=d)
        x[:, -1] = (px * np.float32(1000.0))[:, None, None]
    else:
        np.multiply(centre_depth(depth, mask), np.float32(DEPTH_SCALE), out=d)
    if base == "ds":
        x[:, 1] = mask
    else:
        if rgb is None:
            raise ValueError("preprocess: inputs='rgbd' needs rgb")
        # One pass from uint8 HWC to float32 CHW, written straight into the output.
        np.multiply(np.asarray(rgb).transpose(0, 3, 1, 2), np.float32(1.0 / 255.0), out=x[:, :3], casting="unsafe")
        if imagenet_norm:
            x[:, :3] -= IMAGENET_MEAN[:, None, None]
            x[:, :3] /= IMAGENET_STD[:, None, None]
    return x if batched else x[0]
