"""Network input from a crop: one code path for training, evaluation and prediction.

Depth is centred per region as in the paper ("subtract the mean of the object region and the mean of the
background to the corresponding pixels"): object pixels (mask) lose the mean depth of the object pixels, background
pixels the mean depth of the background pixels, so the network sees shape, not distance. Missing depth (0) is left
out of both means and reads as 0 after centring, i.e. as the mean of its region: a neutral value rather than a
cliff of minus several metres.

Real sensors leave holes; at test time (``inpaint=True``, the default on the eval and predict paths) they are
filled first with Telea's method (``cv2.inpaint``), as the paper does. Training data is synthetic and has holes
only where the renderer's noise model adds them, so training uses ``inpaint=False`` (holes then take the neutral
value described above).

The centred depth is multiplied by ``DEPTH_SCALE`` = 10 / m (i.e. expressed in decimetres), so object-scale
relief of a few centimetres spans about +-1 like the silhouette and RGB channels, the usual conditioning for a
conv layer in front of an ImageNet encoder (in metres it spans about +-0.05). This is a choice of ours, not the
paper's; on the analytic toy set it made no measurable difference over 80 steps (a 14x vs 17x loss drop with
scale 10 vs 1, within run-to-run noise). The factor is saved in checkpoints and checked on load.

Channel layouts (``inputs``):

- ``"ds"``: depth + silhouette, 2 channels ``[centred depth (dm), mask (0/1)]``
- ``"rgbd"``: RGB + depth, 4 channels ``[r, g, b (0..1, or ImageNet-normalised), centred depth (dm)]``
"""

from __future__ import annotations

import cv2
import numpy as np

INPUTS = {"ds": 2, "rgbd": 4}
DEPTH_SCALE = 10.0  # network depth units per metre
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def num_channels(inputs: str) -> int:
    """Input channels of a layout name (``"ds"`` -> 2, ``"rgbd"`` -> 4)."""
    try:
        return INPUTS[inputs]
    except KeyError:
        raise ValueError(f"inputs must be one of {sorted(INPUTS)}, got {inputs!r}") from None


def inpaint_depth(depth: np.ndarray, radius: float = 5.0) -> np.ndarray:
    """Fill missing depth (0, NaN or negative) with Telea inpainting.

    Parameters
    ----------
    depth : (H, W) float32 metres, 0 = missing
    radius : inpainting neighbourhood in pixels

    Returns
    -------
    filled : (H, W) float32 metres; unchanged if nothing or everything is missing
    """
    depth = np.nan_to_num(np.asarray(depth, dtype=np.float32), nan=0.0)
    holes = depth <= 0
    if not holes.any() or holes.all():
        return np.where(holes, 0.0, depth).astype(np.float32)
    # cv2.inpaint's float32 path returns garbage in opencv-python-headless 4.11 (measured: values of -1.5 and 4 m
    # inside a hole of a 1-2 m ramp); its uint16 path is correct, so inpaint a 16-bit copy scaled to the frame's
    # range (0.1 mm steps at 6.5 m) and keep the original values outside the holes.
    scale = 65000.0 / float(depth.max())
    fixed = np.round(np.where(holes, 0.0, depth) * scale).astype(np.uint16)
    filled = cv2.inpaint(fixed, holes.astype(np.uint8), radius, cv2.INPAINT_TELEA).astype(np.float32) / np.float32(scale)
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
    # contiguous axis use numpy's pairwise summation: float32 keeps ~1e-6 m on a 96x128 region at a few metres.
    sum_all, sum_obj = d.sum(axis=1), np.where(obj, d, 0).sum(axis=1)
    n_all, n_obj = valid.sum(axis=1), (obj & valid).sum(axis=1)
    mean_obj = sum_obj / np.maximum(n_obj, 1)
    mean_bg = (sum_all - sum_obj) / np.maximum(n_all - n_obj, 1)
    out = d - np.where(obj, mean_obj[:, None], mean_bg[:, None]).astype(np.float32)
    out *= valid
    return out.reshape(shape)


def preprocess(depth: np.ndarray, mask: np.ndarray, rgb: np.ndarray | None = None, inputs: str = "ds",
               inpaint: bool = False, imagenet_norm: bool = False, out: np.ndarray | None = None) -> np.ndarray:
    """Stack the network input from crops; works on one crop or a batch.

    Parameters
    ----------
    depth : (H, W) or (N, H, W) float32 metres, 0 = missing
    mask : (H, W) or (N, H, W) uint8/bool silhouette
    rgb : (H, W, 3) or (N, H, W, 3) uint8, needed for ``inputs="rgbd"``
    inputs : ``"ds"`` (2 channels) or ``"rgbd"`` (4 channels)
    inpaint : fill depth holes with Telea inpainting first (test time)
    imagenet_norm : normalise RGB with the ImageNet mean/std instead of plain [0, 1]
    out : optional (N, C, H, W) float32 array to write into (batched input only)

    Returns
    -------
    x : (C, H, W) or (N, C, H, W) float32, contiguous; depth channel in ``1 / DEPTH_SCALE`` m units
    """
    num_channels(inputs)
    depth = np.asarray(depth, dtype=np.float32)
    batched = depth.ndim == 3
    if not batched:
        depth, mask = depth[None], np.asarray(mask)[None]
        rgb = None if rgb is None else np.asarray(rgb)[None]
    if inpaint:
        depth = np.stack([inpaint_depth(d) for d in depth])
    n, h, w = depth.shape
    x = np.empty((n, num_channels(inputs), h, w), np.float32) if out is None else out
    if x.shape != (n, num_channels(inputs), h, w) or x.dtype != np.float32:
        raise ValueError(f"preprocess: out has shape {x.shape} {x.dtype}, needs {(n, num_channels(inputs), h, w)} float32")
    d = x[:, 0] if inputs == "ds" else x[:, 3]
    np.multiply(centre_depth(depth, mask), np.float32(DEPTH_SCALE), out=d)
    if inputs == "ds":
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
