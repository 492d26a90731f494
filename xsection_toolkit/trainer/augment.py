"""Training-time augmentation of object crops, applied by :class:`~xsection_toolkit.trainer.data.ShardDataset`.

Small synthetic sets overfit fast (the validation loss of a plain run bottoms out after a few epochs); these
transforms make each epoch show new crops that are still physically consistent:

- **horizontal flip** of every image field together. A flipped crop is exactly the crop of the mirrored full
  frame with the mirrored box ``(W - x1, y0, W - x0, y1)``, and thickness is unchanged by mirroring the scene,
  so the target stays correct; ``crop_box`` is updated when present (:func:`flip`).
- **box jitter and scale**: the crop is re-sampled from a slightly moved and scaled box in its own pixel-corner
  coordinates, with the crop contract's own resampling (``dataset_spec.crop.crop_and_resize``: bilinear RGB and
  thickness, hole-aware depth, coverage mask; outside the crop is zero = missing depth, no object), as a detector
  box that is a little off would give; ``crop_box`` is mapped to the matching full-frame box (:func:`rebox`).
- **depth noise and holes**: Kinect-like ``N(0, (a z^2)^2)`` noise with ``a`` drawn per crop, and small holes
  (depth 0) dropped at random, more on the silhouette's edge where real sensors lose depth.
- **silhouette erosion / dilation** of the *input* silhouette by 1-2 px (an imperfect segmentation); the loss mask
  and the thickness target stay those of the ground truth.
- **RGB colour jitter** (``rgbd`` input): per-channel gain, brightness and contrast.

Everything is drawn from a ``numpy`` generator handed in by the caller (the dataset seeds it from the run seed,
the epoch and the batch's sample indices, so a resumed run sees the same augmented batches).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np

from xsection_toolkit.dataset_spec.crop import crop_and_resize

# Resampling mode of each crop field in the crop contract (dataset_spec/crop.py, SPEC.md).
_MODES = {"rgb": "linear", "depth": "depth", "mask": "mask", "thickness": "linear"}
#: Silhouettes that follow the crop's geometry like ``mask`` (by coverage) when present.
_SILHOUETTES = ("mask_in", "amodal_mask")


@dataclass
class AugmentConfig:
    """Probabilities and ranges of the augmentations (each crop draws its own)."""

    flip: float = 0.5                  # probability of a horizontal flip
    box: float = 0.5                   # probability of a box jitter / scale
    box_shift: float = 0.05            # max centre shift, fraction of the crop size
    box_scale: tuple = (0.9, 1.1)      # box size factor range (> 1 zooms out)
    depth_noise_at_1m: float = 0.003   # max std of the depth noise at 1 m (m); std grows with z^2
    holes: float = 0.5                 # probability of dropping depth holes
    hole_fraction: float = 0.03        # max fraction of pixels seeding a hole (each 1-3 px wide)
    silhouette: float = 0.3            # probability of eroding or dilating the input silhouette
    silhouette_px: int = 2             # max erosion / dilation radius (px)
    colour: float = 0.8                # probability of an RGB colour jitter
    gain: float = 0.15                 # per-channel gain range 1 +- gain
    brightness: float = 0.1            # brightness offset range +- (fraction of 255)
    contrast: float = 0.2              # contrast range 1 +- contrast

    @classmethod
    def from_value(cls, value) -> "AugmentConfig | None":
        """None/False -> None; True -> defaults; a dict -> those fields over the defaults; an instance as is."""
        if value is None or value is False:
            return None
        if value is True:
            return cls()
        if isinstance(value, cls):
            return value
        if isinstance(value, dict):
            known = set(asdict(cls()))
            unknown = sorted(set(value) - known)
            if unknown:
                raise ValueError(f"train config: field 'augment' has unknown key(s) {unknown}; known: {sorted(known)}")
            return cls(**value)
        raise ValueError(f"train config: field 'augment' must be true/false or a mapping, got {value!r}")


def flip(sample: dict) -> dict:
    """Mirror one crop left-right: image fields (H, W[, 3]) reversed along W; ``crop_box`` (4,) float64
    pixel-corner box becomes ``(W_frame - x1, y0, W_frame - x0, y1)`` with ``image_size`` (2,) = (W_frame, H_frame).
    """
    out = dict(sample)
    for name in _MODES:
        if name in out:
            out[name] = np.ascontiguousarray(out[name][:, ::-1])
    for name in _SILHOUETTES:
        if name in out:
            out[name] = np.ascontiguousarray(out[name][:, ::-1])
    if "crop_box" in out:
        if "image_size" not in out:
            raise ValueError("augment.flip: a crop_box needs image_size to be mirrored")
        x0, y0, x1, y1 = np.asarray(out["crop_box"], np.float64)
        fw = float(np.asarray(out["image_size"])[0])
        out["crop_box"] = np.array([fw - x1, y0, fw - x0, y1])
    return out


def rebox(sample: dict, sub_box) -> dict:
    """Re-sample one crop from ``sub_box`` = (a0, b0, a1, b1), a box in the crop's own pixel-corner coordinates
    ((0, 0, W, H) is the identity), at the crop's size. Image fields use the crop contract's modes (RGB and
    thickness bilinear, depth hole-aware, mask by coverage); ``crop_box`` (full-frame px) becomes the matching
    full-frame box, so the result is (up to the second resampling) the crop of that box.
    """
    out = dict(sample)
    h, w = sample["depth"].shape
    for name, mode in _MODES.items():
        if name in out:
            out[name] = crop_and_resize(out[name], sub_box, (w, h), mode)
    for name in _SILHOUETTES:
        if name in out:
            out[name] = crop_and_resize(out[name], sub_box, (w, h), "mask")
    if "crop_box" in out:
        x0, y0, x1, y1 = np.asarray(out["crop_box"], np.float64)
        sx, sy = (x1 - x0) / w, (y1 - y0) / h
        a0, b0, a1, b1 = (float(v) for v in sub_box)
        out["crop_box"] = np.array([x0 + a0 * sx, y0 + b0 * sy, x0 + a1 * sx, y0 + b1 * sy])
    # Resampled thickness is only meaningful on the (resampled) object; keep the contract's 0 off it.
    if "thickness" in out:
        out["thickness"] = np.where(out["mask"] > 0, out["thickness"], 0).astype(np.float32)
    return out


def random_sub_box(rng: np.random.Generator, w: int, h: int, cfg: AugmentConfig) -> tuple[float, ...]:
    """A 4:3-preserving box around the crop centre, moved by up to ``box_shift`` and scaled in ``box_scale``."""
    s = float(rng.uniform(*cfg.box_scale))
    cx, cy = w / 2 + rng.uniform(-1, 1) * cfg.box_shift * w, h / 2 + rng.uniform(-1, 1) * cfg.box_shift * h
    return (cx - s * w / 2, cy - s * h / 2, cx + s * w / 2, cy + s * h / 2)


def corrupt_depth(depth: np.ndarray, mask: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """(H, W) float32 m depth with z^2-scaled noise and random holes (0); ``mask`` (H, W) the silhouette."""
    d = depth.astype(np.float32, copy=True)
    valid = d > 0
    a = rng.uniform(0, cfg.depth_noise_at_1m)
    if a > 0:
        d[valid] += (rng.normal(size=int(valid.sum())) * a * d[valid] ** 2).astype(np.float32)
    if rng.random() < cfg.holes:
        frac = rng.uniform(0, cfg.hole_fraction)
        m = mask.astype(np.uint8)
        edge = (cv2.dilate(m, np.ones((3, 3), np.uint8)) - cv2.erode(m, np.ones((3, 3), np.uint8))) > 0
        # Edges lose depth five times as often as the interior, as on structured-light sensors.
        p = np.where(edge, 5 * frac, frac)
        seeds = (rng.random(d.shape) < p).astype(np.uint8)
        size = int(rng.integers(1, 4))
        holes = cv2.dilate(seeds, np.ones((size, size), np.uint8)) > 0
        d[holes] = 0.0
    return np.maximum(d, 0.0)


def morph_silhouette(mask: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """(H, W) uint8 silhouette eroded or dilated (equally likely) by 1..``silhouette_px`` px."""
    r = int(rng.integers(1, cfg.silhouette_px + 1))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    m = mask.astype(np.uint8)
    out = cv2.erode(m, kernel) if rng.random() < 0.5 else cv2.dilate(m, kernel)
    return out if out.any() else m  # never erase a small object's silhouette entirely


def jitter_colour(rgb: np.ndarray, rng: np.random.Generator, cfg: AugmentConfig) -> np.ndarray:
    """(H, W, 3) uint8 with per-channel gain, brightness offset and contrast about the crop mean."""
    x = rgb.astype(np.float32)
    x *= (1 + rng.uniform(-cfg.gain, cfg.gain, size=3)).astype(np.float32)
    mean = x.mean()
    x = (x - mean) * np.float32(1 + rng.uniform(-cfg.contrast, cfg.contrast)) + mean
    x += np.float32(rng.uniform(-cfg.brightness, cfg.brightness) * 255)
    return np.clip(np.round(x), 0, 255).astype(np.uint8)


def augment_sample(sample: dict, rng: np.random.Generator, cfg: AugmentConfig, mask_in: str = "mask") -> dict:
    """One crop's augmented fields. In: ``depth`` (H, W) float32 m, ``mask`` (H, W) uint8, ``thickness`` (H, W)
    float32 m, optional ``rgb`` (H, W, 3) uint8, ``amodal_mask`` (H, W) uint8, ``crop_box`` (4,) and
    ``image_size`` (2,). Out: the same keys plus ``mask_in`` (H, W) uint8, the silhouette the network sees, made
    from the field ``mask_in`` names (``"mask"`` or ``"amodal_mask"``; ``mask`` stays the ground truth for the loss).
    """
    s = dict(sample)
    s["mask_in"] = s[mask_in]
    h, w = s["depth"].shape
    if rng.random() < cfg.box:
        s = rebox(s, random_sub_box(rng, w, h, cfg))
        s["mask_in"] = s[mask_in]
    if rng.random() < cfg.flip:
        s = flip(s)
    s["depth"] = corrupt_depth(s["depth"], s["mask"], rng, cfg)
    if rng.random() < cfg.silhouette:
        s["mask_in"] = morph_silhouette(s[mask_in], rng, cfg)
    if "rgb" in s and rng.random() < cfg.colour:
        s["rgb"] = jitter_colour(s["rgb"], rng, cfg)
    return s


def augment_batch(raw: dict, rng: np.random.Generator, cfg: AugmentConfig, mask_in: str = "mask") -> dict:
    """Augment stacked crops in place (``raw[name]`` (N, ...) arrays as ``ShardDataset.read_raw`` returns them)
    and add ``mask_in`` (N, H, W) uint8 made from field ``mask_in``; returns ``raw``."""
    n = len(raw["depth"])
    raw["mask_in"] = np.empty_like(raw["mask"])
    for i in range(n):
        s = augment_sample({k: v[i] for k, v in raw.items() if k != "mask_in"}, rng, cfg, mask_in)
        for k, v in s.items():
            raw[k][i] = v
    return raw
