"""Occupancy IoU / precision / recall (the paper's 3-D evaluation) and a per-frame DF-vs-thickness evaluator.

Definitions (standard ones; the paper's text writes ``P = p_t / (p_t + n_t)`` and calls ``n_t`` "the number of
true negatives", which would not be a precision - the intended quantity, and the one computed here, divides by
the false positives):

- ``TP`` = predicted occupied and occupied in the ground truth, ``FP`` = predicted occupied but free in the
  ground truth, ``FN`` = occupied in the ground truth but not predicted occupied, ``TN`` = the rest;
- ``IoU = TP / (TP + FP + FN)``, ``precision = TP / (TP + FP)``, ``recall = TP / (TP + FN)``;
- a ratio whose denominator is 0 is ``NaN`` (undefined), never 0 or 1.

"Predicted occupied" is a volume's :meth:`~xsection_toolkit.fusion.TSDFVolume.occupancy`, so unknown (never observed)
voxels count as not occupied: over all voxels of the grid a missed object voxel is a false negative whether it was
seen as free or never seen at all.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from xsection_toolkit.dataset_spec.files import write_bytes_atomic
from xsection_toolkit.fusion.grid import VoxelGrid
from xsection_toolkit.fusion.volume import OCCUPANCY_RULES, TSDFVolume

__all__ = ["OccupancyMetrics", "occupancy_metrics", "FusionEvaluator", "RULE_TEXT", "plot_curves"]

RULE_TEXT = {
    "paper": "observed (weight > 0) and TSDF < 1, i.e. below the truncation value tau in normalised units "
    "(the paper's rule; the occupied set reaches up to tau in front of each surface)",
    "inside": "observed (weight > 0) and TSDF < 0 (inside the surface)",
}
METHODS = ("df", "ours")
METHOD_LABEL = {"df": "DF", "ours": "Ours"}
METRICS = ("iou", "precision", "recall")
METRIC_LABEL = {"iou": "IoU", "precision": "Precision", "recall": "Recall"}


@dataclass(frozen=True)
class OccupancyMetrics:
    """Confusion counts (voxels) and the three ratios (NaN where undefined)."""

    iou: float
    precision: float
    recall: float
    tp: int
    fp: int
    fn: int
    tn: int


def _ratio(num: int, den: int) -> float:
    return num / den if den else math.nan


def occupancy_metrics(pred, gt, region=None) -> OccupancyMetrics:
    """IoU, precision and recall of ``pred`` against ``gt`` (bool arrays of one shape, e.g. (nx, ny, nz)).

    ``region``: optional bool array of the same shape; only voxels where it is true are counted.
    """
    pred = np.asarray(pred)
    gt = np.asarray(gt)
    if pred.dtype != bool or gt.dtype != bool:
        raise ValueError(f"pred/gt: expected bool arrays, got {pred.dtype} and {gt.dtype}")
    if pred.shape != gt.shape:
        raise ValueError(f"pred: shape {pred.shape} does not match gt {gt.shape}")
    if region is not None:
        region = np.asarray(region)
        if region.shape != gt.shape or region.dtype != bool:
            raise ValueError(f"region: expected a bool array of shape {gt.shape}, got {region.dtype} {region.shape}")
        pred, gt = pred[region], gt[region]
    n = pred.size
    tp = int(np.count_nonzero(pred & gt))
    p = int(np.count_nonzero(pred))
    g = int(np.count_nonzero(gt))
    fp, fn = p - tp, g - tp
    iou, precision, recall = _ratio(tp, tp + fp + fn), _ratio(tp, tp + fp), _ratio(tp, tp + fn)
    return OccupancyMetrics(iou, precision, recall, tp, fp, fn, n - tp - fp - fn)


def _atomic_write(path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes_atomic(path, data, per_thread=True)


class FusionEvaluator:
    """Fuse frames into a DF volume (depth only) and a thickness volume ("Ours") side by side and record
    IoU / precision / recall of both after every frame, as in the paper's Figure 8 and Table 3.

    Parameters
    ----------
    grid : :class:`VoxelGrid` (or a :class:`TSDFVolume`, whose grid is used) shared by both volumes and the GT.
    truncation : ``tau`` in metres.
    gt : (nx, ny, nz) bool ground-truth occupancy on ``grid`` (e.g. :func:`~xsection_toolkit.fusion.voxelize_meshes`).
    rule : occupancy rule, "paper" (default) or "inside" (see :meth:`TSDFVolume.occupancy`).
    region : optional (nx, ny, nz) bool; metrics only over these voxels. Default: all voxels of the grid.
    **volume_kwargs : passed to both :class:`TSDFVolume` (``device``, ``carve_behind``, ``warn_outside``).
    """

    def __init__(self, grid, truncation, gt, rule="paper", region=None, **volume_kwargs):
        g = getattr(grid, "grid", grid)
        if not isinstance(g, VoxelGrid):
            raise TypeError(f"grid: expected a VoxelGrid or a TSDFVolume, got {type(grid).__name__}")
        if rule not in OCCUPANCY_RULES:
            raise ValueError(f"rule: expected one of {OCCUPANCY_RULES}, got {rule!r}")
        gt = np.asarray(gt)
        if gt.shape != g.shape or gt.dtype != bool:
            raise ValueError(f"gt: expected a bool array of the grid's shape {g.shape}, got {gt.dtype} {gt.shape}")
        if region is not None:
            region = np.asarray(region)
            if region.shape != g.shape or region.dtype != bool:
                raise ValueError(f"region: expected a bool array of shape {g.shape}, got {region.dtype} {region.shape}")
        self.grid = g
        self.gt = gt
        self.rule = rule
        self.region = region
        self.df = TSDFVolume.from_grid(g, truncation, **volume_kwargs)
        self.ours = TSDFVolume.from_grid(g, truncation, **volume_kwargs)
        self.rows: list[dict] = []

    @property
    def settings(self) -> dict:
        """What the numbers mean: occupancy rule, voxel set, grid and truncation."""
        n_all = int(np.prod(self.grid.shape))
        voxels = (
            f"all voxels of the grid ({n_all}); unobserved voxels count as not occupied"
            if self.region is None
            else f"voxels inside the given region ({int(self.region.sum())} of {n_all}); unobserved voxels count as "
            "not occupied"
        )
        return {
            "occupancy_rule": self.rule,
            "occupancy_rule_text": RULE_TEXT[self.rule],
            "voxels": voxels,
            "grid_shape": list(self.grid.shape),
            "voxel_size_m": self.grid.voxel_size,
            "bounds_min_m": self.grid.bounds_min.tolist(),
            "bounds_max_m": self.grid.bounds_max.tolist(),
            "truncation_m": self.df.truncation,
            "carve_behind": self.df.carve_behind,
            "gt_occupied_voxels": int(self.gt.sum()),
            "methods": {"df": "depth-only TSDF averaging (DF)", "ours": "thickness-enhanced TSDF fusion"},
        }

    def add_frame(self, depth_m, K, world_from_camera, thickness_m, mask=None, frame_id=None,
                  thickness_sigma_m=None, **integrate_kwargs) -> dict:
        """Integrate one frame into both volumes (DF ignores ``thickness_m``) and record the metrics; returns the
        row ``{"frame", "frame_id", "rule", "voxels" ("all" or "region"), "df_iou", ..., "ours_recall", "df_tp",
        ...}``. ``thickness_sigma_m`` (and ``max_sigma_ratio`` in ``integrate_kwargs``) go to the thickness
        volume's :meth:`TSDFVolume.integrate` (uncertainty-aware fusion)."""
        if thickness_m is None:
            raise ValueError("thickness_m: the thickness volume needs a thickness image (0 where there is none)")
        self.df.integrate(depth_m, K, world_from_camera, mask=mask)
        self.ours.integrate(depth_m, K, world_from_camera, thickness_m=thickness_m, mask=mask,
                            thickness_sigma_m=thickness_sigma_m, **integrate_kwargs)
        row = {"frame": len(self.rows), "frame_id": "" if frame_id is None else str(frame_id), "rule": self.rule,
               "voxels": "all" if self.region is None else "region"}
        for name, vol in (("df", self.df), ("ours", self.ours)):
            m = occupancy_metrics(vol.occupancy(self.rule), self.gt, self.region)
            for k, val in asdict(m).items():
                row[f"{name}_{k}"] = val
        self.rows.append(row)
        return row

    def summary(self, reduce="mean") -> dict:
        """``{"df": {"iou", "precision", "recall"}, "ours": {...}}``: the mean over frames (the paper's Table 3,
        "averaged over the first 50 frames") or the values after the ``"last"`` frame (NaN-aware mean)."""
        if not self.rows:
            raise ValueError("summary: no frames added yet")
        out = {}
        for meth in METHODS:
            out[meth] = {}
            for k in METRICS:
                vals = np.array([r[f"{meth}_{k}"] for r in self.rows], dtype=float)
                if reduce == "mean":
                    out[meth][k] = float(np.nanmean(vals)) if np.any(np.isfinite(vals)) else math.nan
                elif reduce == "last":
                    out[meth][k] = float(vals[-1])
                else:
                    raise ValueError(f"reduce: expected 'mean' or 'last', got {reduce!r}")
        return out

    def markdown_table(self, reduce="mean", title=None) -> str:
        """The paper's Table 3 layout: columns DF | Ours, rows IoU / Precision / Recall, followed by a line
        stating frames, reduction, occupancy rule and voxel set."""
        s = self.summary(reduce)
        head = title or "Sequence"
        lines = [f"| {head} | DF | Ours |", "|---|---|---|"]
        for k in METRICS:
            lines.append(f"| {METRIC_LABEL[k]} | {s['df'][k]:.3f} | {s['ours'][k]:.3f} |")
        how = "mean over frames" if reduce == "mean" else "after the last frame"
        st = self.settings
        lines.append("")
        lines.append(
            f"{len(self.rows)} frames, {how}. Occupancy rule '{st['occupancy_rule']}': {st['occupancy_rule_text']}. "
            f"Voxels: {st['voxels']}. Grid {tuple(st['grid_shape'])} at {st['voxel_size_m'] * 1000:.2f} mm, "
            f"truncation {st['truncation_m'] * 1000:.2f} mm."
        )
        return "\n".join(lines) + "\n"

    def to_csv(self, path) -> None:
        """One row per frame (columns of :meth:`add_frame`, which name the rule and voxel set); the full settings
        go to :meth:`to_json`."""
        if not self.rows:
            raise ValueError("to_csv: no frames added yet")
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=list(self.rows[0].keys()), lineterminator="\n")
        w.writeheader()
        w.writerows(self.rows)
        _atomic_write(path, buf.getvalue().encode())

    def to_json(self, path) -> None:
        """``{"settings", "frames": rows, "mean": ..., "last": ...}`` (NaN written as null)."""
        def clean(x):
            if isinstance(x, float) and not math.isfinite(x):
                return None
            if isinstance(x, dict):
                return {k: clean(v) for k, v in x.items()}
            if isinstance(x, list):
                return [clean(v) for v in x]
            return x

        doc = {"settings": self.settings, "frames": self.rows}
        if self.rows:
            doc["mean"] = self.summary("mean")
            doc["last"] = self.summary("last")
        _atomic_write(path, (json.dumps(clean(doc), indent=2) + "\n").encode())

    def plot(self, path, title=None) -> None:
        """PNG like the paper's Figure 8: IoU, precision and recall against the frame index, Ours red solid, DF blue
        dashed (drawn with OpenCV)."""
        if not self.rows:
            raise ValueError("plot: no frames added yet")
        series = {meth: {k: [r[f"{meth}_{k}"] for r in self.rows] for k in METRICS} for meth in METHODS}
        plot_curves(path, series, title or f"rule '{self.rule}', {self.settings['voxels'].split(';')[0]}")


# Further methods of :func:`plot_curves` (BGR), after Ours (red) and DF (blue): green, violet, orange, teal.
_EXTRA_COLOURS = ((40, 160, 40), (160, 40, 160), (0, 140, 255), (140, 140, 0))


def plot_curves(path, series: dict, title: str, labels: dict | None = None) -> None:
    """PNG like the paper's Figure 8 for any methods: ``series`` {method: {"iou"|"precision"|"recall": [value per
    frame]}} (equal lengths), ``labels`` {method: legend text} (default: the key). "df" is drawn blue dashed,
    "ours" red solid, others solid in further colours, in ``series`` order."""
    import cv2

    img = _plot_panels(series, title, labels)
    ok, png = cv2.imencode(".png", img)
    if not ok:
        raise RuntimeError("plot: PNG encoding failed")
    _atomic_write(path, png.tobytes())


def _plot_panels(series: dict, title: str, labels: dict | None = None) -> np.ndarray:
    """Three stacked panels (one per metric), y in [0, 1], x = frame index; BGR uint8 image."""
    import cv2

    labels = {m: (labels or {}).get(m, METHOD_LABEL.get(m, m)) for m in series}
    extra = iter(_EXTRA_COLOURS * 4)

    W, PH, L, R, T, B = 900, 230, 70, 20, 40, 40
    H = T + 3 * PH + B
    img = np.full((H, W, 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    n = len(next(iter(series.values()))["iou"])
    xmax = max(n - 1, 1)
    colour = {m: {"ours": (0, 0, 220), "df": (200, 80, 0)}.get(m) or next(extra) for m in series}
    cv2.putText(img, title[:110], (L, 25), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    for p, k in enumerate(METRICS):
        y0, y1 = T + p * PH + 10, T + (p + 1) * PH - 20
        x0, x1 = L, W - R

        def X(i):
            return int(round(x0 + (x1 - x0) * i / xmax))

        def Y(val):
            return int(round(y1 - (y1 - y0) * min(max(val, 0.0), 1.0)))

        for t in np.linspace(0, 1, 6):
            cv2.line(img, (x0, Y(t)), (x1, Y(t)), (225, 225, 225), 1)
            cv2.putText(img, f"{t:.1f}", (x0 - 35, Y(t) + 4), font, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
        step = max(1, int(math.ceil(n / 10)))
        for i in range(0, n, step):
            cv2.line(img, (X(i), y1), (X(i), y1 + 4), (0, 0, 0), 1)
            cv2.putText(img, str(i), (X(i) - 6, y1 + 16), font, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
        cv2.rectangle(img, (x0, y0), (x1, y1), (0, 0, 0), 1)
        cv2.putText(img, METRIC_LABEL[k], (x0 + 8, y0 + 18), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        for meth in series:
            vals = series[meth][k]
            pts = [(X(i), Y(v)) for i, v in enumerate(vals) if v is not None and math.isfinite(v)]
            if len(pts) == 1:
                cv2.circle(img, pts[0], 3, colour[meth], -1, cv2.LINE_AA)
            elif meth == "df":
                _dashed(img, pts, colour[meth])
            else:
                cv2.polylines(img, [np.array(pts, np.int32)], False, colour[meth], 2, cv2.LINE_AA)
        if p == 0:
            lx = x1 - 100 - 8 * max(len(labels[m]) for m in series)
            for j, meth in enumerate(sorted(series, key=lambda m: m == "df")):  # DF last, as before
                ly = y0 + 15 + 18 * j
                if meth == "df":
                    _dashed(img, [(lx, ly), (lx + 40, ly)], colour[meth])
                else:
                    cv2.line(img, (lx, ly), (lx + 40, ly), colour[meth], 2, cv2.LINE_AA)
                cv2.putText(img, labels[meth], (lx + 48, ly + 4), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "frame", (W // 2 - 20, H - 8), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def _dashed(img, pts, colour, dash=8.0):
    """Dashed polyline: the on/off pattern follows the arc length, so short segments still read as dashes."""
    import cv2

    pts = np.asarray(pts, float)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    if cum[-1] == 0:
        return
    for s0 in np.arange(0.0, cum[-1], 2 * dash):
        s1 = min(s0 + dash, cum[-1])
        ts = np.concatenate([[s0], cum[(cum > s0) & (cum < s1)], [s1]])
        xy = np.stack([np.interp(ts, cum, pts[:, 0]), np.interp(ts, cum, pts[:, 1])], axis=1)
        cv2.polylines(img, [np.round(xy).astype(np.int32)], False, colour, 2, cv2.LINE_AA)
