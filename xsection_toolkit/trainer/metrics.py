"""2-D thickness metrics (paper, "2D Evaluation", Table 1) and the masked L2 loss.

Metrics are taken over object pixels with valid ground truth (``mask & t > 0``; t = 0 cannot be divided by), and
**pooled over every such pixel of the dataset** (sums accumulated over all images, divided once), as the paper's
"over N pixels" reads; large objects therefore weigh more than in a mean of per-image values.

- ``abs_rel  = mean(|t - p| / t)``
- ``sq_rel   = mean((t - p)^2 / t)``          (metres)
- ``rmse     = sqrt(mean((t - p)^2))``        (metres)
- ``rmse_log = sqrt(mean((log t - log p)^2))``

Predictions are first clamped at 0 (a negative thickness is meaningless; the prediction path clamps the same way),
and, for the log only, at ``LOG_EPS`` = 1e-4 m (0.1 mm), so an empty prediction costs a finite, large error.

The training loss is L2 over object pixels: ``sum(mask * (p - t)^2) / sum(mask)`` pooled over the batch. The paper
minimises L2 between predicted and ground-truth thickness; thickness is 0 off the object by definition and the
evaluation only looks at object pixels, so the background would only spend capacity on a trivial constant.
"""

from __future__ import annotations

import math

import numpy as np

LOG_EPS = 1e-4
METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log")
TABLE_ROWS = {"abs_rel": "absolute relative difference", "sq_rel": "sqr relative difference",
              "rmse": "RMSE (linear)", "rmse_log": "RMSE (log)"}


def masked_l2(pred, target, mask):
    """Mean squared error over mask pixels (torch tensors (N, 1, H, W)); 0 if the batch has no object pixel."""
    m = mask.to(pred.dtype)
    return ((pred - target) ** 2 * m).sum() / m.sum().clamp_min(1.0)


class ThicknessMetrics:
    """Pooled accumulator of the four metrics; ``update`` any number of times, then ``compute``."""

    def __init__(self):
        self.n = 0
        self.sums = dict.fromkeys(("abs_rel", "sq_rel", "sq", "sq_log"), 0.0)

    def update(self, target: np.ndarray, pred: np.ndarray, mask: np.ndarray) -> None:
        """Add pixels; arrays of the same shape, e.g. (N, 1, H, W): thickness m, prediction m, silhouette."""
        t = np.asarray(target, dtype=np.float64)
        p = np.asarray(pred, dtype=np.float64)
        sel = np.asarray(mask).astype(bool) & (t > 0) & np.isfinite(t)
        t, p = t[sel], np.maximum(np.nan_to_num(p[sel], nan=0.0), 0.0)
        d = t - p
        self.n += t.size
        self.sums["abs_rel"] += float(np.sum(np.abs(d) / t))
        self.sums["sq_rel"] += float(np.sum(d * d / t))
        self.sums["sq"] += float(np.sum(d * d))
        self.sums["sq_log"] += float(np.sum((np.log(t) - np.log(np.maximum(p, LOG_EPS))) ** 2))

    def compute(self) -> dict:
        """``{abs_rel, sq_rel, rmse, rmse_log, pixels}``; NaN metrics if no pixel was seen."""
        n = self.n
        if n == 0:
            return {**dict.fromkeys(METRIC_NAMES, math.nan), "pixels": 0}
        s = self.sums
        return {"abs_rel": s["abs_rel"] / n, "sq_rel": s["sq_rel"] / n, "rmse": math.sqrt(s["sq"] / n),
                "rmse_log": math.sqrt(s["sq_log"] / n), "pixels": n}


def thickness_metrics(target: np.ndarray, pred: np.ndarray, mask: np.ndarray) -> dict:
    """The four metrics of one set of arrays (see module docstring)."""
    acc = ThicknessMetrics()
    acc.update(target, pred, mask)
    return acc.compute()


def format_table(columns: dict[str, dict], title: str | None = None) -> str:
    """Text table in the layout of the paper's Table 1: metric rows, one column per entry of ``columns``."""
    names = list(columns)
    first = max(len(v) for v in TABLE_ROWS.values()) + 2
    widths = [max(len(n), 9) + 2 for n in names]
    lines = [title] if title else []
    lines.append(" " * first + "".join(n.rjust(w) for n, w in zip(names, widths)))
    for key, label in TABLE_ROWS.items():
        lines.append(label.ljust(first) + "".join(f"{columns[n][key]:.3f}".rjust(w) for n, w in zip(names, widths)))
    return "\n".join(lines)
