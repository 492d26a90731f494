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
``thickness_loss(kind="l2+log")`` adds the squared log error (the RMSE(log) metric's square) to the L2, made
dimensionless by the train split's mean thickness.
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


LOSSES = ("l2", "l2+log")


def log_l2(pred, target, mask):
    """Mean squared log error over mask pixels with ``target > 0`` (torch (N, 1, H, W), metres): the square of
    the RMSE(log) metric, predictions clamped at :data:`LOG_EPS` as the metric clamps them (below it the term has
    no gradient; the L2 term of :func:`thickness_loss` still pulls such a pixel up). 0 if no such pixel."""
    import torch

    m = (mask.to(pred.dtype) * (target > 0).to(pred.dtype))
    d = torch.log(pred.clamp_min(LOG_EPS)) - torch.log(target.clamp_min(LOG_EPS))
    return (d * d * m).sum() / m.sum().clamp_min(1.0)


def thickness_loss(pred, target, mask, kind: str = "l2", scale_m: float = 1.0):
    """The training loss without an uncertainty head (torch (N, 1, H, W) tensors, thickness in metres).

    ``kind="l2"``: :func:`masked_l2` (m^2), the paper's. ``kind="l2+log"``: ``masked_l2 / scale_m^2 +
    log_l2``, dimensionless, both terms about 1 for the mean-thickness predictor when ``scale_m`` is the train
    split's mean object thickness. The L2 term alone is ruled by thick parts; the log term weighs every pixel by
    its relative error, so the thin rims near silhouette edges, where thickness goes to zero and the mean-baseline
    is off by orders of magnitude, are learnt within a short run too (BENCHMARKS.md, the 400-step recipe).
    """
    if kind == "l2":
        return masked_l2(pred, target, mask)
    if kind == "l2+log":
        if not scale_m > 0:
            raise ValueError(f"thickness_loss: scale_m must be > 0 m, got {scale_m!r}")
        return masked_l2(pred, target, mask) / (scale_m * scale_m) + log_l2(pred, target, mask)
    raise ValueError(f"train config: field 'loss' must be one of {LOSSES}, got {kind!r}")


def nll_loss(pred, log_scale, target, mask, family: str):
    """Negative log-likelihood per mask pixel (constant terms dropped), pooled over the batch like :func:`masked_l2`.

    ``log_scale`` s (N, 1, H, W): Laplace ``|t - p| exp(-s) + s`` (scale b = exp(s)); Gaussian
    ``0.5 (t - p)^2 exp(-2 s) + s`` (sigma = exp(s)). Thickness in metres, so s is about log(error in m).
    """
    import torch

    m = mask.to(pred.dtype)
    s = log_scale.clamp(-20.0, 5.0)  # keeps exp() finite on the first steps of a bad start
    d = pred - target
    if family == "laplace":
        per_px = d.abs() * torch.exp(-s) + s
    elif family == "gaussian":
        per_px = 0.5 * d * d * torch.exp(-2.0 * s) + s
    else:
        raise ValueError(f"uncertainty family must be 'laplace' or 'gaussian', got {family!r}")
    return (per_px * m).sum() / m.sum().clamp_min(1.0)


# Probability that |error| < k sigma (sigma = the standard deviation) under each family, k = 1, 2: what a
# calibrated model's pixel fractions should be. Gaussian: erf(k / sqrt 2); Laplace: 1 - exp(-k sqrt 2).
EXPECTED_WITHIN = {"gaussian": {1: math.erf(1 / math.sqrt(2)), 2: math.erf(2 / math.sqrt(2))},
                   "laplace": {1: 1 - math.exp(-math.sqrt(2)), 2: 1 - math.exp(-2 * math.sqrt(2))}}
RELIABILITY_LEVELS = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99)


def _central_interval_halfwidth(level: float, family: str) -> float:
    """K such that P(|error| < k sigma) = level, sigma the standard deviation."""
    if family == "laplace":
        return -math.log(1.0 - level) / math.sqrt(2.0)
    from statistics import NormalDist

    return NormalDist().inv_cdf(0.5 + level / 2.0)


class CalibrationMetrics:
    """Pooled calibration of predicted per-pixel standard deviations over object pixels with GT > 0.

    ``compute`` gives the fraction of pixels whose error is within 1 and 2 predicted sigmas (``within_1sigma``,
    ``within_2sigma``), what a calibrated model of the family would give (``expected_1sigma``, ...), the mean
    predicted sigma and the RMSE (m), and the reliability curve: for each nominal central-interval level
    (:data:`RELIABILITY_LEVELS`) the observed fraction of pixels inside it.
    """

    def __init__(self, family: str):
        if family not in EXPECTED_WITHIN:
            raise ValueError(f"uncertainty family must be 'laplace' or 'gaussian', got {family!r}")
        self.family = family
        self.k = np.array([_central_interval_halfwidth(q, family) for q in RELIABILITY_LEVELS])
        self.n, self.inside, self.within = 0, np.zeros(len(self.k), np.int64), np.zeros(2, np.int64)
        self.sum_sigma, self.sum_sq = 0.0, 0.0

    def update(self, target: np.ndarray, pred: np.ndarray, sigma: np.ndarray, mask: np.ndarray) -> None:
        """Arrays of one shape, e.g. (N, 1, H, W): thickness m, prediction m, predicted std m, silhouette."""
        t = np.asarray(target, np.float64)
        sel = np.asarray(mask).astype(bool) & (t > 0) & np.isfinite(t)
        err = np.abs(t[sel] - np.maximum(np.asarray(pred, np.float64)[sel], 0.0))
        sig = np.maximum(np.asarray(sigma, np.float64)[sel], 1e-12)
        z = err / sig
        self.n += z.size
        self.within += np.array([(z < 1).sum(), (z < 2).sum()])
        self.inside += (z[None, :] < self.k[:, None]).sum(axis=1)
        self.sum_sigma += float(sig.sum())
        self.sum_sq += float((err * err).sum())

    def compute(self) -> dict:
        """The calibration figures of the pixels added so far."""
        n = max(self.n, 1)
        exp = EXPECTED_WITHIN[self.family]
        return {"family": self.family, "pixels": self.n,
                "within_1sigma": float(self.within[0] / n) if self.n else math.nan,
                "within_2sigma": float(self.within[1] / n) if self.n else math.nan,
                "expected_1sigma": exp[1], "expected_2sigma": exp[2],
                "mean_sigma_m": self.sum_sigma / n if self.n else math.nan,
                "rmse_m": math.sqrt(self.sum_sq / n) if self.n else math.nan,
                "reliability": {"levels": list(RELIABILITY_LEVELS),
                                "observed": [float(v / n) if self.n else math.nan for v in self.inside]}}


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
