"""The fixed-budget recipe's loss: ``loss="l2+log"`` (``metrics.thickness_loss``) and its wiring into the trainer."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
from conftest import require  # noqa: E402 - skips here, fails in CI (XSECTION_REQUIRE_ALL) without torch

torch = require("torch", "pip install -e '.[train]'")
require("torchvision", "pip install -e '.[train]'")

from xsection_toolkit.trainer.metrics import LOG_EPS, log_l2, masked_l2, thickness_loss  # noqa: E402
from xsection_toolkit.trainer.toydata import write_toy_dataset  # noqa: E402
from xsection_toolkit.trainer.train import PRESETS, TrainConfig, train  # noqa: E402

pytestmark = pytest.mark.torch


def _batch(seed: int = 0):
    """(pred, target, mask), (2, 1, 6, 8) float32 m: thickness 0..8 cm with some zero-thickness mask pixels
    (grazing rims) and some predictions at or below zero."""
    rng = np.random.default_rng(seed)
    t = rng.uniform(0.0, 0.08, (2, 1, 6, 8)).astype(np.float32)
    t[0, 0, 0, :3] = 0.0
    m = (rng.uniform(size=t.shape) < 0.8).astype(np.float32)
    m[0, 0, 0, :3] = 1.0
    p = (t + rng.normal(0, 0.01, t.shape)).astype(np.float32)
    p[1, 0, 2, :2] = (-0.01, 0.0)
    return torch.from_numpy(p), torch.from_numpy(t), torch.from_numpy(m)


def test_log_term_is_the_square_of_the_rmse_log_metric():
    p, t, m = _batch()
    sel = (m.numpy() > 0) & (t.numpy() > 0)
    want = np.mean((np.log(np.maximum(p.numpy()[sel], LOG_EPS)) - np.log(t.numpy()[sel])) ** 2)
    assert float(log_l2(p, t, m)) == pytest.approx(want, rel=1e-5)


def test_l2_is_the_papers_loss_and_l2_log_adds_the_log_term_dimensionless():
    p, t, m = _batch(1)
    assert float(thickness_loss(p, t, m, "l2")) == float(masked_l2(p, t, m))
    scale = 0.04
    want = float(masked_l2(p, t, m)) / scale**2 + float(log_l2(p, t, m))
    assert float(thickness_loss(p, t, m, "l2+log", scale)) == pytest.approx(want, rel=1e-6)
    # Dimensionless: the same scene in millimetres (and its mean thickness with it) gives the same loss.
    # (values kept above LOG_EPS in both units, where the clamp is absolute)
    q, tt = p.clamp_min(1e-3), torch.where(t > 0, t.clamp_min(1e-3), t)
    k = 1000.0
    assert float(thickness_loss(q * k, tt * k, m, "l2+log", scale * k)) == pytest.approx(
        float(thickness_loss(q, tt, m, "l2+log", scale)), rel=1e-4)
    exact = thickness_loss(t.clamp_min(LOG_EPS), t, m, "l2+log", scale)
    assert float(exact) < 1e-6  # a perfect prediction costs nothing (the rims at t = 0 are left out of the log)
    with pytest.raises(ValueError, match="loss"):
        thickness_loss(p, t, m, "l1")
    with pytest.raises(ValueError, match="scale_m"):
        thickness_loss(p, t, m, "l2+log", 0.0)


def test_l2_log_gradient_is_finite_and_pulls_every_pixel_toward_its_target():
    p, t, m = _batch(2)
    p = p.clone().requires_grad_(True)
    thickness_loss(p, t, m, "l2+log", 0.04).backward()
    g = p.grad.numpy()
    assert np.isfinite(g).all()
    sel = (m.numpy() > 0) & (t.numpy() > 0) & (np.abs(p.detach().numpy() - t.numpy()) > 1e-4)
    # Gradient descent moves each object pixel toward its target: grad has the sign of (p - t).
    assert (np.sign(g[sel]) == np.sign(p.detach().numpy()[sel] - t.numpy()[sel])).all()
    assert (g[m.numpy() == 0] == 0).all()  # off the mask nothing is learnt


def test_the_log_term_weighs_thin_rims_that_l2_ignores():
    """The same 2 mm error costs L2 the same on a 3 mm rim as on a 6 cm body; the log term costs the rim ~60x more."""
    t = torch.tensor([0.003, 0.06]).reshape(1, 1, 1, 2)
    m = torch.ones_like(t)
    err = torch.tensor([0.002, 0.0]).reshape(1, 1, 1, 2)
    rim, body = t + err, t + err.flip(-1)
    assert float(masked_l2(rim, t, m)) == pytest.approx(float(masked_l2(body, t, m)))
    assert float(log_l2(rim, t, m)) > 50 * float(log_l2(body, t, m))


def test_a_run_refuses_an_unknown_loss_before_any_step(tmp_path):
    data = write_toy_dataset(tmp_path / "toy", 1, 4, val_every=2)
    with pytest.raises(ValueError, match="'loss' must be one of"):
        train(TrainConfig(data=[str(data)], out=str(tmp_path / "run"), backbone="resnet18", inputs="ds",
                          pretrained=None, batch_size=2, max_steps=1, num_workers=0, progress=False, device="cpu",
                          loss="huber"))
    assert not (tmp_path / "run" / "last.pt").exists()


def test_a_run_trains_on_the_loss_it_names(tmp_path):
    """Two steps each with the same seed: ``l2+log`` reports the dimensionless loss (order 1), ``l2`` metres^2."""
    torch.set_num_threads(1)
    data = write_toy_dataset(tmp_path / "toy", 1, 6, val_every=3)
    losses = {}
    for kind in ("l2", "l2+log"):
        out = tmp_path / kind.replace("+", "_")
        train(TrainConfig(data=[str(data)], out=str(out), backbone="resnet18", inputs="ds", pretrained=None,
                          batch_size=2, max_steps=2, lr=1e-4, num_workers=0, progress=False, device="cpu",
                          loss=kind))
        with open(out / "metrics.csv", newline="") as fh:
            losses[kind] = float(list(csv.DictReader(fh))[-1]["train_loss"])
    assert all(math.isfinite(v) for v in losses.values())
    assert losses["l2"] < 0.05 < losses["l2+log"], losses


def test_the_small_data_preset_is_the_400_step_recipe():
    """What BENCHMARKS.md measured: l2+log, flips as the only augmentation, batch 32, the object head, the pixel
    size as an input and inpainted holes (bench_recipe.py)."""
    from xsection_toolkit.trainer.augment import AugmentConfig

    cfg = TrainConfig.from_dict({**PRESETS["small-data"], "data": ["d"]})
    assert (cfg.loss, cfg.batch_size, cfg.uncertainty, cfg.crop_gain) == ("l2+log", 32, None, None)
    assert (cfg.object_loss, cfg.scale_input, cfg.inpaint) == (1.0, True, True)
    aug = AugmentConfig.from_value(cfg.augment)
    assert aug.flip > 0 and aug.box == aug.holes == aug.silhouette == aug.colour == aug.depth_noise_at_1m == 0
