"""Training loop: Adam on the masked L2 loss, per-epoch validation, checkpoints, resumable.

Defaults follow the paper ("Results"): 40 epochs, learning rate 1e-5, batch 50, ImageNet-pretrained encoder; the
10 % validation split is a property of the dataset (its ``split`` field), not of the trainer. Fine-tuning on
YCB-Video-aligned shards is ``init_from=<synthetic run>/best.pt`` with e.g. ``epochs=10``. A config file holds
:class:`TrainConfig` fields, e.g. (YAML)::

    data: [data/ycbv-aligned]
    out: runs/ycbv-finetune
    init_from: runs/synthetic/best.pt
    epochs: 10

Beyond the paper (all off by default, so the defaults stay the paper's; ``PRESETS`` names both settings):
a learning-rate schedule (``lr_schedule`` cosine or step, with linear warm-up), early stopping after
``early_stopping`` epochs without a better validation loss, training augmentation (``augment``, see
:mod:`~xsection_toolkit.trainer.augment`), the U-Net decoder (``decoder="unet"``) and the per-pixel uncertainty
head (``uncertainty="laplace" | "gaussian"``, trained with the negative log-likelihood; its validation loss is
then the NLL, and best.pt / early stopping follow it).

Reproducibility: one seed sets torch, numpy and ``random``; the batch order of epoch ``e`` depends only on
``(seed, e)`` and DataLoader worker seeds on ``(seed, e)`` too, so ``resume`` from ``last.pt`` (saved at the end
of each epoch and when ``max_steps`` stops a run, possibly mid-epoch) replays exactly the batches an uninterrupted
run would see; on the CPU the weights come out bit-identical (tested). On CUDA, kernels are not bit-deterministic.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import random
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from xsection_toolkit.dataset_spec.files import atomic_write
from xsection_toolkit.trainer import checkpoint as ckpt_io
from xsection_toolkit.trainer.augment import AugmentConfig
from xsection_toolkit.trainer.data import EpochBatchSampler, ShardDataset, make_loader
from xsection_toolkit.trainer.metrics import CalibrationMetrics, ThicknessMetrics, masked_l2, nll_loss
from xsection_toolkit.trainer.model import XSectionNet
from xsection_toolkit.trainer.plots import training_curves
from xsection_toolkit.trainer.preprocess import DEPTH_SCALE, SCALE_UNIT_PX

CSV_FIELDS = ("epoch", "step", "train_loss", "val_loss", "val_abs_rel", "val_sq_rel", "val_rmse", "val_rmse_log",
              "lr", "seconds")
LR_SCHEDULES = ("constant", "cosine", "step")

# Named starting points for TrainConfig (below a config file and explicit flags). "paper" is the dataclass
# defaults, spelled out; "small-data" is the setting of the learning benchmark (benchmarks/bench_learning.py) for
# a few hundred synthetic crops trained from scratch on a CPU: a ResNet-18 with skip connections, augmentation,
# a higher learning rate (random initialisation tolerates it; the paper's 1e-5 is for a pretrained encoder) with
# cosine decay, and early stopping. BENCHMARKS.md has what it measured.
PRESETS = {
    "paper": {"backbone": "resnet50", "decoder": "plain", "pretrained": "imagenet", "epochs": 40, "lr": 1e-5,
              "batch_size": 50, "lr_schedule": "constant", "augment": False, "early_stopping": None},
    "small-data": {"backbone": "resnet18", "decoder": "unet", "pretrained": None, "epochs": 40, "lr": 1e-3,
                   "batch_size": 32, "weight_decay": 1e-4, "lr_schedule": "cosine", "warmup_steps": 20,
                   "augment": True, "early_stopping": 8},
}


@dataclass
class TrainConfig:
    """Everything a run depends on; saved in every checkpoint and as ``config.json`` in the run folder."""

    data: list[str] = field(default_factory=list)        # dataset folders; their "train" split is trained on
    out: str = "runs/xsection"                            # run folder: checkpoints, metrics.csv, curves.png
    val_data: list[str] | None = None                     # folders for validation ("val" split); default: data
    backbone: str | None = None                           # resnet18/34/50/101; None: resnet50 or init_from's
    inputs: str | None = None                             # "ds", "rgbd", "ds+scale" or "rgbd+scale"; None: "ds" or init_from's
    mask_input: str | None = None                         # silhouette input: "visible" mask or "amodal"; None: visible or init_from's
    decoder_channels: list[int] | None = None             # five decoder widths; None: model default
    decoder: str | None = None                            # "plain" (paper) or "unet"; None: plain or init_from's
    uncertainty: str | None = None                        # None, "laplace" or "gaussian": log-scale head + NLL loss
    pretrained: str | None = "imagenet"                   # "imagenet" (cache only), a .pth path, or None
    init_from: str | None = None                          # checkpoint to fine-tune from (weights only)
    epochs: int = 40
    lr: float = 1e-5
    batch_size: int = 50
    weight_decay: float = 0.0
    lr_schedule: str = "constant"                         # "constant", "cosine" (to lr_min_factor * lr), "step"
    lr_min_factor: float = 0.01                           # cosine: final lr / lr
    lr_step_epochs: int = 10                              # step: multiply lr by lr_step_gamma every this many epochs
    lr_step_gamma: float = 0.1
    warmup_steps: int = 0                                 # linear warm-up from 0 over this many steps
    early_stopping: int | None = None                     # stop after this many epochs without a better val loss
    augment: bool | dict = False                          # training augmentation (trainer/augment.py AugmentConfig)
    steps_per_epoch: int | None = None                    # cap batches per epoch (quick runs)
    max_steps: int | None = None                          # stop after this many steps in total (resumable)
    val_batches: int | None = None                        # cap validation batches per epoch
    read_block: int = 1                                   # shuffle blocks of consecutive samples (faster reads)
    num_workers: int = 2
    seed: int = 0
    device: str = "auto"                                  # "auto" (CUDA if available), "cpu", "cuda", "cuda:1"
    threads: int | None = None                            # torch intra-op CPU threads (None: torch's default)
    amp: bool = True                                      # mixed precision, CUDA only
    imagenet_norm: bool = False                           # ImageNet-normalise RGB (rgbd)
    progress: bool = True                                 # tqdm bars

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        """A config from a dict of field values; unknown keys are an error naming them."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"train config: unknown field(s) {unknown}; known: {sorted(names)}")
        d = dict(d)
        for key in ("data", "val_data"):
            if isinstance(d.get(key), (str, os.PathLike)):
                d[key] = [str(d[key])]
        return cls(**d)

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> "TrainConfig":
        """Read a YAML (``.yaml``/``.yml``) or JSON config whose keys are this class's field names."""
        return cls.from_dict(load_config_file(path))


def learning_rate(config: TrainConfig, step: int, steps_per_epoch: int) -> float:
    """The learning rate of optimiser step ``step`` (0-based): a pure function of the step, so a resumed run
    continues the same schedule. ``steps_per_epoch`` sets the schedule's length (``epochs * steps_per_epoch``)."""
    if config.lr_schedule not in LR_SCHEDULES:
        raise ValueError(f"train config: field 'lr_schedule' must be one of {LR_SCHEDULES}, got {config.lr_schedule!r}")
    lr = config.lr
    if config.warmup_steps and step < config.warmup_steps:
        return lr * (step + 1) / config.warmup_steps
    if config.lr_schedule == "cosine":
        total = max(config.epochs * steps_per_epoch - config.warmup_steps, 1)
        frac = min(max(step - config.warmup_steps, 0) / total, 1.0)
        return lr * (config.lr_min_factor + (1 - config.lr_min_factor) * 0.5 * (1 + math.cos(math.pi * frac)))
    if config.lr_schedule == "step":
        return lr * config.lr_step_gamma ** (step // max(config.lr_step_epochs * steps_per_epoch, 1))
    return lr


def load_config_file(path: str | os.PathLike) -> dict:
    """The fields of a YAML or JSON training config file."""
    path = Path(path)
    text = path.read_text()
    if path.suffix.lower() in (".yaml", ".yml"):
        import yaml

        d = yaml.safe_load(text) or {}
    else:
        d = json.loads(text)
    if not isinstance(d, dict):
        raise ValueError(f"{path}: a train config must be a mapping of field names to values")
    return d


def pick_device(name: str = "auto") -> torch.device:
    """``auto``: CUDA when torch sees it, else the CPU; any other name as torch spells it."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def seed_everything(seed: int) -> None:
    """Seed Python, NumPy and torch."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _amp_enabled(config: TrainConfig, device: torch.device) -> bool:
    return bool(config.amp) and device.type == "cuda"


@torch.no_grad()
def validate(model: XSectionNet, loader, device: torch.device, amp: bool = False, max_batches: int | None = None,
             progress: bool = False, keep: int = 0) -> dict:
    """Pooled masked L2 loss and the four metrics over a loader; ``keep`` > 0 also returns the first samples.

    Returns ``{loss, abs_rel, sq_rel, rmse, rmse_log, pixels}`` (+ ``samples`` = dict of (keep, H, W) arrays).
    ``loss`` is the training objective: the masked L2 (m^2), or with an uncertainty head the pooled negative
    log-likelihood, and then ``l2`` (m^2) and ``calibration`` (:class:`CalibrationMetrics`) too; ``samples``
    then holds ``sigma`` (keep, H, W) m as well.
    """
    from tqdm import tqdm

    from xsection_toolkit.trainer.model import sigma_from_log_scale

    model.eval()
    family = getattr(model, "uncertainty", None)
    acc, sq, nll, n, kept_n = ThicknessMetrics(), 0.0, 0.0, 0, 0
    cal = CalibrationMetrics(family) if family else None
    kept: dict[str, list] = {"x": [], "thickness": [], "mask": [], "pred": [], **({"sigma": []} if family else {})}
    for b, (x, t, m) in enumerate(tqdm(loader, desc="validate", leave=False, disable=not progress)):
        if max_batches is not None and b >= max_batches:
            break
        x = x.to(device, non_blocking=True)
        with torch.autocast(device.type, dtype=torch.float16, enabled=amp):
            p, s = model.forward_all(x)
        p = p.float().cpu()
        mf = m.float()
        sq += float(((p - t) ** 2 * mf).sum(dtype=torch.float64))
        n += int(mf.sum())
        acc.update(t.numpy(), p.numpy(), m.numpy())
        sigma = None
        if family:
            s = s.float().cpu()
            nll += float(nll_loss(p, s, t, m, family)) * float(mf.sum())
            sigma = sigma_from_log_scale(s, family)
            cal.update(t.numpy(), p.numpy(), sigma.numpy(), m.numpy())
        if kept_n < keep:
            for k, v in (("x", x.cpu()), ("thickness", t), ("mask", m), ("pred", p), ("sigma", sigma)):
                if k in kept:
                    kept[k].append(v[:, 0].numpy() if k != "x" else v.numpy())
            kept_n += len(x)
    out = {"loss": sq / n if n else math.nan, **acc.compute()}
    if family:
        out.update(loss=nll / n if n else math.nan, l2=sq / n if n else math.nan, calibration=cal.compute())
    if keep and kept["x"]:
        out["samples"] = {k: np.concatenate(v)[:keep] for k, v in kept.items()}
    return out


def _read_rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _write_rows(path: Path, rows: list[dict]) -> None:
    with atomic_write(path) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=CSV_FIELDS)
        w.writeheader()
        w.writerows(rows)


def _fmt(v) -> str:
    return f"{v:.6g}" if isinstance(v, float) else str(v)


def train(config: TrainConfig, resume: bool = False, overwrite: bool = False) -> dict:
    """Run (or continue) a training run; returns a summary dict (last validation, best, paths).

    ``resume=True`` continues ``config.out/last.pt`` with the stored model, optimiser, position and RNG states; the
    stored config is used except for the fields that only say where, how far or how loud to run (``out``,
    ``epochs``, ``max_steps``, ``num_workers``, ``device``, ``threads``, ``progress``, ``val_batches``), which come from
    ``config``, and ``data``/``val_data`` when ``config`` gives them (moved folders).
    """
    from tqdm import tqdm

    config = dataclasses.replace(config)  # resolved fields are filled in below; leave the caller's object alone
    out = Path(config.out)
    last_path, best_path = out / "last.pt", out / "best.pt"
    if resume:
        state = ckpt_io.load(last_path)
        stored = TrainConfig.from_dict(state["config"])
        for key in ("out", "epochs", "max_steps", "num_workers", "device", "threads", "progress", "val_batches"):
            setattr(stored, key, getattr(config, key))
        # Dataset folders may have moved since: paths given now win, none given keeps the stored ones.
        stored.data = config.data or stored.data
        stored.val_data = config.val_data if config.val_data is not None else stored.val_data
        config = stored
    elif last_path.exists() and not overwrite:
        raise FileExistsError(f"{last_path}: a run already exists here; resume it (--resume) or pass --overwrite")
    if not config.data:
        raise ValueError("train config: 'data' needs at least one dataset folder")
    out.mkdir(parents=True, exist_ok=True)

    device = pick_device(config.device)
    amp = _amp_enabled(config, device)
    if config.threads:
        torch.set_num_threads(config.threads)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True  # fixed crop-sized inputs: let cuDNN pick its fastest kernels once
    seed_everything(config.seed)

    init = ckpt_io.load(config.init_from) if (config.init_from and not resume) else None
    arch = dict(init["model_config"]) if init else {}
    for key, default in (("backbone", "resnet50"), ("inputs", "ds"), ("decoder", "plain")):
        want = getattr(config, key)
        have = arch.get(key, default)
        if init and want is not None and want != have:
            raise ValueError(f"init_from {config.init_from}: checkpoint has {key}={have!r}, config asks {want!r}")
        setattr(config, key, want or have)
    if config.decoder_channels is None and init:
        config.decoder_channels = arch["decoder_channels"]
    # The silhouette the network was trained on is part of what it expects at test time, like its inputs.
    have = (init["config"].get("mask_input") or "visible") if init else "visible"
    if init and config.mask_input is not None and config.mask_input != have:
        raise ValueError(f"init_from {config.init_from}: checkpoint has mask_input={have!r}, config asks "
                         f"{config.mask_input!r}")
    config.mask_input = config.mask_input or have
    augment = AugmentConfig.from_value(config.augment)  # checks the field before any work

    model = XSectionNet(config.backbone, config.inputs, pretrained=None if (init or resume) else config.pretrained,
                        decoder_channels=config.decoder_channels, decoder=config.decoder,
                        uncertainty=config.uncertainty)
    if init:
        # A fine-tuning run may add an uncertainty head to a checkpoint without one: the head's extra output
        # channel then starts from this model's fresh initialisation.
        own = model.state_dict()
        for k, v in init["model"].items():
            if k in own and own[k].shape != v.shape and k.startswith("decoder.4.conv2"):
                own[k][: v.shape[0]] = v
                init["model"][k] = own[k]
    if init:
        model.load_state_dict(init["model"])
    config.decoder_channels = list(model.decoder_channels)
    model.to(device)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    scaler = torch.amp.GradScaler("cuda", enabled=amp)

    train_ds = ShardDataset(config.data, "train", config.inputs, imagenet_norm=config.imagenet_norm,
                            augment=augment, augment_seed=config.seed, mask_input=config.mask_input)
    val_ds = ShardDataset(config.val_data or config.data, "val", config.inputs, imagenet_norm=config.imagenet_norm,
                          mask_input=config.mask_input)
    if len(train_ds) == 0:
        raise ValueError(f"{config.data}: no samples in the 'train' split")
    if len(val_ds) == 0:
        warnings.warn(f"{config.val_data or config.data}: no samples in the 'val' split; validation metrics are "
                      f"NaN and best.pt simply follows last.pt", stacklevel=2)

    epoch, batch_in_epoch, step, best, stale_epochs = 0, 0, 0, math.inf, 0
    weights_source = model.weights_source if not init else f"init_from {config.init_from}"
    if resume:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        scaler.load_state_dict(state["scaler"])
        epoch, batch_in_epoch, step = state["epoch"], state["batch_in_epoch"], state["step"]
        best, baseline = state["best_val_loss"], state["train_mean_thickness"]
        stale_epochs = state.get("stale_epochs", 0)
        weights_source = state.get("weights_source", "unknown")
        ckpt_io.set_rng_state(state["rng"])
    else:
        baseline = train_ds.mean_object_thickness()
    (out / "config.json").write_text(json.dumps(dataclasses.asdict(config), indent=2))

    metrics_path = out / "metrics.csv"
    rows = [r for r in _read_rows(metrics_path) if int(r["step"]) <= step] if resume else []
    run_seconds = 0.0

    def payload(done_epoch: int, in_epoch: int) -> dict:
        return {"model": model.state_dict(), "optimizer": opt.state_dict(), "scaler": scaler.state_dict(),
                "epoch": done_epoch, "batch_in_epoch": in_epoch, "step": step, "best_val_loss": best,
                "rng": ckpt_io.rng_state(), "config": dataclasses.asdict(config), "model_config": model.config(),
                # Checkpoints have always recorded [height, width] as crop_size (the dataset's is (W, H)).
                "train_mean_thickness": baseline, "crop_size": list(train_ds.crop_size[::-1]), "depth_scale": DEPTH_SCALE,
                "scale_unit_px": SCALE_UNIT_PX,
                "crop_margin": train_ds.crop_margin, "stale_epochs": stale_epochs,
                "weights_source": weights_source}

    last_val: dict = {}
    bad_steps = 0
    stopped_early = False
    while epoch < config.epochs and (config.max_steps is None or step < config.max_steps):
        if config.early_stopping and stale_epochs >= config.early_stopping:
            stopped_early = True
            break
        sampler = EpochBatchSampler(len(train_ds), config.batch_size, config.seed, epoch,
                                    start_batch=batch_in_epoch, max_batches=config.steps_per_epoch,
                                    block=config.read_block)
        train_ds.epoch = epoch  # augmentation draws follow (seed, epoch, indices), as the batch order does
        loader = make_loader(train_ds, sampler, num_workers=config.num_workers,
                             seed=config.seed * 100_003 + epoch, pin_memory=device.type == "cuda")
        model.train()
        t0, loss_sum, loss_n = time.time(), 0.0, 0
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{config.epochs}", leave=False, disable=not config.progress,
                   initial=batch_in_epoch, total=sampler.num_batches())
        for x, t, m in bar:
            x, t, m = (v.to(device, non_blocking=True) for v in (x, t, m))
            for group in opt.param_groups:
                group["lr"] = learning_rate(config, step, sampler.num_batches())
            with torch.autocast(device.type, dtype=torch.float16, enabled=amp):
                p, s = model.forward_all(x)
            # The loss itself in float32.
            loss = (nll_loss(p.float(), s.float(), t, m, config.uncertainty) if config.uncertainty
                    else masked_l2(p.float(), t, m))
            opt.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()
            scaler.step(opt)
            scaler.update()
            step += 1
            batch_in_epoch += 1
            value = float(loss.detach())
            # A few non-finite losses happen under AMP (GradScaler then skips the step); many in a row mean the
            # run has diverged (e.g. a learning rate far too high) and further steps would only waste time.
            bad_steps = 0 if math.isfinite(value) else bad_steps + 1
            if bad_steps >= 10:
                raise FloatingPointError(f"{out}: loss not finite for 10 steps in a row (step {step}); "
                                         f"lower the learning rate (lr={config.lr:g})")
            if math.isfinite(value):
                loss_sum += value
                loss_n += 1
            bar.set_postfix(loss=f"{loss_sum / loss_n:.3g}")
            if config.max_steps is not None and step >= config.max_steps:
                break
        bar.close()
        epoch_done = batch_in_epoch >= sampler.num_batches()

        val_loader = make_loader(val_ds, batch_size=config.batch_size, num_workers=config.num_workers,
                                 seed=config.seed) if len(val_ds) else []
        last_val = validate(model, val_loader, device, amp, config.val_batches, config.progress)
        run_seconds += time.time() - t0
        progress_epoch = epoch + batch_in_epoch / max(sampler.num_batches(), 1)
        if epoch_done:
            epoch, batch_in_epoch = epoch + 1, 0
        improved = last_val["loss"] < best or not len(val_ds)
        if improved and len(val_ds):
            best = last_val["loss"]
        if epoch_done:
            stale_epochs = 0 if improved else stale_epochs + 1
        ckpt_io.save(last_path, payload(epoch, batch_in_epoch))
        if improved:
            ckpt_io.link_or_copy(last_path, best_path)

        rows.append({"epoch": round(progress_epoch, 4), "step": step,
                     "train_loss": loss_sum / loss_n if loss_n else math.nan, "val_loss": last_val["loss"],
                     **{f"val_{k}": last_val[k] for k in ("abs_rel", "sq_rel", "rmse", "rmse_log")},
                     "lr": opt.param_groups[0]["lr"], "seconds": round(time.time() - t0, 2)})
        _write_rows(metrics_path, [{k: _fmt(v) for k, v in r.items()} for r in rows])
        training_curves(rows, out / "curves.png")
        # The per-epoch line is the run's record, so it prints with or without bars (tqdm.write keeps bars intact).
        r = rows[-1]
        (tqdm.write if config.progress else print)(
            f"epoch {r['epoch']:g} step {step}: train {r['train_loss']:.4g}  val {r['val_loss']:.4g}  "
            f"abs_rel {r['val_abs_rel']:.4g}  rmse {r['val_rmse']:.4g} m")

    return {"out": str(out), "last": str(last_path), "best": str(best_path) if best_path.exists() else None,
            "step": step, "epoch": epoch, "best_val_loss": best, "val": last_val, "stopped_early": stopped_early,
            "train_mean_thickness": baseline, "seconds": run_seconds}
