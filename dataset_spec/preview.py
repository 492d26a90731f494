"""Preview images: colour-mapped depth and thickness, instance overlays, contact sheets (PNG via OpenCV)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from xsection_toolkit.dataset_spec.files import atomic_write


def colorize(values: np.ndarray, vmin: float | None = None, vmax: float | None = None,
             colormap: int = cv2.COLORMAP_TURBO) -> np.ndarray:
    """(H, W) float -> (H, W, 3) uint8 RGB; zeros (no data) stay black. Range from the non-zero values by default."""
    valid = values > 0
    if vmin is None or vmax is None:
        nz = values[valid]
        lo, hi = (float(nz.min()), float(nz.max())) if nz.size else (0.0, 1.0)
        vmin = lo if vmin is None else vmin
        vmax = hi if vmax is None else vmax
    scaled = np.clip((values - vmin) / max(vmax - vmin, 1e-9), 0, 1)
    bgr = cv2.applyColorMap((scaled * 255).astype(np.uint8), colormap)
    rgb = bgr[..., ::-1].copy()
    rgb[~valid] = 0
    return rgb


def instance_overlay(rgb: np.ndarray, instance: np.ndarray, opacity: float = 0.5) -> np.ndarray:
    """(H, W, 3) uint8 with each instance id tinted by a fixed colour."""
    rng = np.random.default_rng(7)
    palette = rng.integers(60, 255, size=(int(instance.max()) + 1, 3)).astype(np.float32)
    out = rgb.astype(np.float32)
    fg = instance > 0
    out[fg] = (1 - opacity) * out[fg] + opacity * palette[instance[fg]]
    return out.astype(np.uint8)


def mask_image(mask: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 white-on-black image of a (H, W) mask (non-zero = white)."""
    return np.repeat((mask > 0).astype(np.uint8)[..., None] * 255, 3, axis=2)


#: Colour of the occluded part of an object (amodal but not visible) in :func:`amodal_image`, RGB.
OCCLUDED_RGB = (255, 140, 0)


def amodal_image(mask: np.ndarray, amodal: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 of (H, W) masks: the visible silhouette white, the occluded rest of the amodal one orange."""
    out = mask_image(mask)
    out[(amodal > 0) & ~(mask > 0)] = OCCLUDED_RGB
    return out


def hstack(images: list[np.ndarray], pad: int = 2) -> np.ndarray:
    """Images (H_i, W_i, 3) uint8 side by side, resized to the tallest height, ``pad`` white pixels apart."""
    h = max(i.shape[0] for i in images)
    cols = []
    for img in images:
        if img.shape[0] != h:
            img = cv2.resize(img, (round(img.shape[1] * h / img.shape[0]), h), interpolation=cv2.INTER_NEAREST)
        cols += [img, np.full((h, pad, 3), 255, np.uint8)]
    return np.concatenate(cols[:-1], axis=1)


def vstack(rows: list[np.ndarray], pad: int = 2) -> np.ndarray:
    """Rows (H_i, W_i, 3) uint8 stacked top to bottom, padded white to the widest, ``pad`` pixels apart."""
    w = max(r.shape[1] for r in rows)
    out = []
    for r in rows:
        r = np.pad(r, ((0, 0), (0, w - r.shape[1]), (0, 0)), constant_values=255)
        out += [r, np.full((pad, w, 3), 255, np.uint8)]
    return np.concatenate(out[:-1], axis=0)


def label(img: np.ndarray, text: str) -> np.ndarray:
    """A copy of ``img`` (H, W, 3) uint8 with ``text`` written in its top-left corner."""
    out = img.copy()
    cv2.putText(out, text, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def write_png(path: Path, rgb: np.ndarray) -> None:
    """Write an RGB uint8 image atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path, keep_suffix=True) as tmp:  # cv2 picks the encoder from the suffix
        if not cv2.imwrite(str(tmp), np.ascontiguousarray(rgb[..., ::-1])):
            raise OSError(f"{path}: could not write PNG")


def render_previews(arrays: dict, out_stem: Path) -> list[Path]:
    """PNGs of one rendered view: RGB, depth, thickness, instance overlay (whichever arrays exist)."""
    written = []
    if "rgb" in arrays:
        written.append((out_stem.with_name(out_stem.name + "_rgb.png"), arrays["rgb"]))
    if "depth" in arrays:
        written.append((out_stem.with_name(out_stem.name + "_depth.png"), colorize(arrays["depth"])))
    if "thickness" in arrays:
        written.append((out_stem.with_name(out_stem.name + "_thickness.png"), colorize(arrays["thickness"])))
    if "instance" in arrays:
        base = arrays.get("rgb", np.zeros((*arrays["instance"].shape, 3), np.uint8))
        written.append((out_stem.with_name(out_stem.name + "_instance.png"), instance_overlay(base, arrays["instance"])))
    for path, img in written:
        write_png(path, img)
    return [p for p, _ in written]


def colorbar(vmin: float, vmax: float, height: int, unit: str = "mm", scale: float = 1000.0, width: int = 64,
             colormap: int = cv2.COLORMAP_TURBO) -> np.ndarray:
    """A vertical colour bar, (height, width, 3) uint8 RGB, for values in [vmin, vmax] (in the array's own
    unit, e.g. metres) labelled at top, middle and bottom in ``unit`` after multiplying by ``scale``."""
    ramp = np.linspace(1.0, 0.0, max(height, 2))[:, None]
    bar = cv2.applyColorMap((ramp * 255).astype(np.uint8), colormap)[..., ::-1]
    out = np.full((height, width, 3), 255, np.uint8)
    out[:, :12] = np.repeat(bar[:height], 12, axis=1)
    font, size = cv2.FONT_HERSHEY_SIMPLEX, 0.33
    for frac, y in ((1.0, 9), (0.5, height // 2 + 3), (0.0, height - 3)):
        value = (vmin + frac * (vmax - vmin)) * scale
        text = f"{value:.0f}" if abs(value) >= 10 else f"{value:.2g}"
        cv2.putText(out, text, (14, y), font, size, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(out, unit, (14, min(height // 4 + 3, height - 14)), font, size, (90, 90, 90), 1, cv2.LINE_AA)
    return out


def with_colorbar(tile: np.ndarray, vmin: float, vmax: float, unit: str = "mm", scale: float = 1000.0) -> np.ndarray:
    """``tile`` (H, W, 3) with a :func:`colorbar` of its value range on the right."""
    return np.concatenate([tile, colorbar(vmin, vmax, tile.shape[0], unit, scale)], axis=1)


def value_range(values: np.ndarray, percentiles: tuple[float, float] | None = None) -> tuple[float, float]:
    """(low, high) of the non-zero values (0 means no data), optionally robust percentiles; (0, 1) if none."""
    nz = values[values > 0]
    if not nz.size:
        return 0.0, 1.0
    if percentiles:
        lo, hi = np.percentile(nz, percentiles)
    else:
        lo, hi = nz.min(), nz.max()
    return float(lo), float(max(hi, lo + 1e-6))
