"""PNG figures drawn with OpenCV only (no matplotlib): training curves and sample grids."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from xsection_toolkit.dataset_spec.files import write_bytes_atomic

_COLOURS = [(200, 90, 30), (40, 120, 230), (60, 170, 60), (150, 60, 160)]  # BGR
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    if not math.isfinite(lo) or not math.isfinite(hi) or hi <= lo:
        return [lo] if math.isfinite(lo) else []
    step = 10 ** math.floor(math.log10((hi - lo) / n))
    for m in (1, 2, 5, 10):
        if (hi - lo) / (m * step) <= n:
            step *= m
            break
    return list(np.arange(math.ceil(lo / step) * step, hi + 1e-12 * abs(hi), step))


def line_chart(series: dict[str, tuple[np.ndarray, np.ndarray]], title: str, xlabel: str = "epoch",
               log_y: bool = False, size: tuple[int, int] = (560, 380)) -> np.ndarray:
    """One panel: named ``(x, y)`` curves (NaNs skipped). Returns (H, W, 3) uint8 BGR."""
    w, h = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 70, 15, 30, 45
    pts = {k: (np.asarray(x, float), np.asarray(y, float)) for k, (x, y) in series.items()}
    if log_y:
        pts = {k: (x, np.where(y > 0, np.log10(np.where(y > 0, y, 1)), np.nan)) for k, (x, y) in pts.items()}
    xs = np.concatenate([x[np.isfinite(y)] for x, y in pts.values()] or [np.zeros(0)])
    ys = np.concatenate([y[np.isfinite(y)] for _, y in pts.values()] or [np.zeros(0)])
    cv2.putText(img, title, (left, 20), _FONT, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
    if xs.size == 0:
        cv2.putText(img, "no data yet", (left + 20, h // 2), _FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        return img
    x0, x1 = float(xs.min()), float(xs.max())
    y0, y1 = float(ys.min()), float(ys.max())
    if x1 <= x0:
        x0, x1 = x0 - 0.5, x1 + 0.5
    if y1 <= y0:
        y0, y1 = y0 - 0.5, y1 + 0.5
    pad = 0.05 * (y1 - y0)
    y0, y1 = y0 - pad, y1 + pad

    def to_px(x, y):
        return (left + (x - x0) / (x1 - x0) * (w - left - right), h - bottom - (y - y0) / (y1 - y0) * (h - top - bottom))

    for t in _nice_ticks(y0, y1):
        _, py = to_px(x0, t)
        cv2.line(img, (left, int(py)), (w - right, int(py)), (225, 225, 225), 1)
        label = f"1e{t:g}" if log_y else f"{t:.3g}"
        cv2.putText(img, label, (4, int(py) + 4), _FONT, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    for t in _nice_ticks(x0, x1):
        px, _ = to_px(t, y0)
        cv2.putText(img, f"{t:g}", (int(px) - 8, h - bottom + 16), _FONT, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, xlabel, (w // 2 - 20, h - 8), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for i, (name, (x, y)) in enumerate(pts.items()):
        c = _COLOURS[i % len(_COLOURS)]
        ok = np.isfinite(y)
        p = np.array([to_px(a, b) for a, b in zip(x[ok], y[ok])], np.float64).round().astype(np.int32)
        if len(p) > 1:
            cv2.polylines(img, [p.reshape(-1, 1, 2)], False, c, 2, cv2.LINE_AA)
        for q in p:
            cv2.circle(img, tuple(int(v) for v in q), 3, c, -1, cv2.LINE_AA)
        cv2.putText(img, name, (w - right - 140, top + 18 + 16 * i), _FONT, 0.42, c, 1, cv2.LINE_AA)
    return img


def training_curves(rows: list[dict], path: str | Path) -> None:
    """Write a PNG of train/val loss (log scale) and val abs_rel against epoch from ``metrics.csv`` rows."""
    def col(name):
        return np.array([float(r.get(name, "nan") or "nan") for r in rows])

    ep = col("epoch")
    tl, vl = col("train_loss"), col("val_loss")
    both = np.concatenate([tl, vl])
    # A likelihood loss (uncertainty head) goes negative: plot it on a linear axis.
    positive = bool(np.all(both[np.isfinite(both)] > 0))
    loss = line_chart({"train loss": (ep, tl), "val loss": (ep, vl)},
                      "masked L2 loss (m^2, log10)" if positive else "negative log-likelihood", log_y=positive)
    rel = line_chart({"val abs_rel": (ep, col("val_abs_rel"))}, "val absolute relative difference")
    write_png(path, np.hstack([loss, rel]))


def colourise(values: np.ndarray, lo: float, hi: float, valid: np.ndarray | None = None) -> np.ndarray:
    """(H, W) float -> (H, W, 3) uint8 BGR with the viridis map over [lo, hi]; invalid pixels black."""
    v = np.clip((np.asarray(values, np.float64) - lo) / max(hi - lo, 1e-12), 0, 1)
    img = cv2.applyColorMap((v * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    if valid is not None:
        img[~np.asarray(valid, bool)] = 0
    return img


def sample_grid(depth: np.ndarray, mask: np.ndarray, gt: np.ndarray, pred: np.ndarray, scale: int = 2,
                sigma: np.ndarray | None = None) -> np.ndarray:
    """Rows of [input depth | mask | GT thickness | predicted thickness [| predicted sigma]] for (N, H, W) arrays.

    Depth is scaled per row over its valid pixels; GT and prediction share one scale per row,
    [0, max GT thickness], and both show only the object's pixels; ``sigma`` (N, H, W) m, if given, is shown on
    the same scale as |error| would be. Returns (H', W', 3) uint8 BGR.
    """
    rows = []
    for k, (d, m, t, p) in enumerate(zip(depth, mask, gt, pred)):
        m = m.astype(bool)
        ok = d > 0
        dlo, dhi = (float(d[ok].min()), float(d[ok].max())) if ok.any() else (0.0, 1.0)
        thi = float(t[m].max()) if m.any() and t[m].max() > 0 else 0.1
        tiles = [colourise(d, dlo, dhi, ok), cv2.cvtColor(m.astype(np.uint8) * 255, cv2.COLOR_GRAY2BGR),
                 colourise(t, 0, thi, m), colourise(p, 0, thi, m)]
        if sigma is not None:
            tiles.append(colourise(sigma[k], 0, thi / 4, m))
        tiles = [cv2.resize(x, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST) for x in tiles]
        row = np.hstack([np.pad(x, ((2, 2), (2, 2), (0, 0)), constant_values=255) for x in tiles])
        cv2.putText(row, f"max {thi * 100:.1f} cm", (row.shape[1] - 120, 18), _FONT, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        rows.append(row)
    header = np.full((24, rows[0].shape[1], 3), 255, np.uint8)
    names = ("input depth", "mask", "GT thickness", "predicted") + (("sigma (0..max/4)",) if sigma is not None else ())
    tile_w = rows[0].shape[1] // len(names)
    for i, name in enumerate(names):
        cv2.putText(header, name, (i * tile_w + 6, 17), _FONT, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return np.vstack([header, *rows])


def write_png(path: str | Path, image: np.ndarray) -> None:
    """Write a PNG atomically (temporary name, then rename)."""
    path = Path(path)
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError(f"{path}: PNG encoding failed")
    write_bytes_atomic(path, buf.tobytes())


def reliability_plot(calibration: dict, path: str | Path, title: str = "calibration") -> None:
    """PNG of observed against nominal central-interval coverage (``CalibrationMetrics.compute()`` result):
    a calibrated model lies on the diagonal, an over-confident one below it."""
    levels = np.asarray(calibration["reliability"]["levels"], float)
    observed = np.asarray(calibration["reliability"]["observed"], float)
    img = line_chart({"ideal": (np.r_[0.0, levels, 1.0], np.r_[0.0, levels, 1.0]), "observed": (levels, observed)},
                     f"{title}: fraction inside the central interval ({calibration['family']})",
                     xlabel="nominal level")
    write_png(path, img)
