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
then the NLL, and best.pt / early stopping follow it), and the object head (``object_loss`` > 0: the cross-entropy
of naming each training crop's object, weighted beside the thickness loss; the training folders' object names
are its classes, and the logged train loss includes it).

Budget: ``max_steps``, ``epochs`` and ``steps_per_epoch`` make one number of optimiser steps, whichever ends first
(:func:`step_budget`); the learning-rate schedule and its warm-up are laid over it, so its last step has the
schedule's floor, the progress bars count it, the checkpoint records it and a resumed run keeps it.

Speed on the CPU (:func:`resolve_speed`): torch's threads (one per core, stated in the run's first log line),
channels_last where oneDNN runs it, and bfloat16 autocast only when asked for and the CPU has native kernels.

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
from typing import ClassVar

import numpy as np
import torch

from xsection_toolkit.dataset_spec.files import atomic_write
from xsection_toolkit.trainer import checkpoint as ckpt_io
from xsection_toolkit.trainer.augment import AugmentConfig
from xsection_toolkit.trainer.data import EpochBatchSampler, ShardDataset, make_loader
from xsection_toolkit.trainer.metrics import LOSSES, CalibrationMetrics, ThicknessMetrics, nll_loss, thickness_loss
from xsection_toolkit.trainer.model import XSectionNet
from xsection_toolkit.trainer.plots import training_curves
from xsection_toolkit.trainer.preprocess import DEPTH_SCALE, SCALE_UNIT_PX, is_scaled

CSV_FIELDS = ("epoch", "step", "train_loss", "val_loss", "val_abs_rel", "val_sq_rel", "val_rmse", "val_rmse_log",
              "lr", "seconds")
LR_SCHEDULES = ("constant", "cosine", "step")

# Named starting points for TrainConfig (below a config file and explicit flags). "paper" is the dataclass
# defaults, spelled out; "small-data" is the setting of the learning benchmark (benchmarks/bench_learning.py) for
# a few hundred synthetic crops trained from scratch on a CPU: a ResNet-18 with skip connections, augmentation,
# a higher learning rate (random initialisation tolerates it; the paper's 1e-5 is for a pretrained encoder) with
# cosine decay, and early stopping. BENCHMARKS.md has what it measured.
# Its batch, augmentation and loss are the 400-step recipe (benchmarks/bench_recipe.py, BENCHMARKS.md "The
# 400-step recipe", 1,056-crop learning set, --inputs ds+scale): each doubling of the batch from 8 to 32 bettered
# every held-out-view ratio over three seeds (RMSE 0.85x, 0.79x, 0.72x the mean baseline, RMSE(log) 0.83x,
# 0.76x, 0.66x), at about twice the time per step each (400 steps at batch 32 in 18-20 minutes on a shared
# 2-core CPU, 1 thread); flips alone beat the full augmentation on all six ratios to the mean baseline (batch 8,
# where 400 steps are 4 epochs: held-out views RMSE 0.86x against 0.88x, held-out objects 0.93x against 1.01x);
# the squared log error beside the L2 (loss
# "l2+log") moved the ratios by at most 0.05 either way (abs rel 0.62x against 0.67x, RMSE 0.88x against 0.86x)
# and is kept for the thin rims, where thickness goes to zero and L2 does not look.
# What 400 steps of batch 32 still lacked was telling the objects apart (per object the error was one systematic
# factor, on the training crops too); the object head with weight 1 and the pixel size as an input
# (object_loss, scale_input) took the held-out views from 0.72x / 0.66x to 0.60x / 0.54x over three seeds,
# at the price of the held-out objects (0.81x / 0.79x before, 1.09x / 1.27x after): the preset is for objects
# the training set shows. --object-loss 0 --no-scale-input is the setting for unseen ones.
# Training on crops whose depth holes are filled (inpaint), as evaluation and prediction fill them, took the
# held-out views to 0.58x / 0.53x over the same three seeds (held-out objects 1.11x / 1.24x); shape alone was
# made worse by it (three seeds: 0.73x / 0.71x against 0.72x / 0.66x), so unseen objects also want --no-inpaint.
PRESETS = {
    "paper": {"backbone": "resnet50", "decoder": "plain", "pretrained": "imagenet", "epochs": 40, "lr": 1e-5,
              "batch_size": 50, "lr_schedule": "constant", "augment": False, "early_stopping": None},
    "small-data": {"backbone": "resnet18", "decoder": "unet", "pretrained": None, "epochs": 40, "lr": 1e-3,
                   "batch_size": 32, "weight_decay": 1e-4, "lr_schedule": "cosine", "warmup_steps": 20,
                   "augment": {"box": 0.0, "depth_noise_at_1m": 0.0, "holes": 0.0, "silhouette": 0.0, "colour": 0.0},
                   "loss": "l2+log", "object_loss": 1.0, "scale_input": True, "inpaint": True,
                   "early_stopping": 8},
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
    crop_gain: bool | None = None                         # one learnt gain per crop (model.py); None: off or init_from's
    scale_input: bool | None = None                       # "+scale" pixel size as an input channel too (model.py); None: off or init_from's
    loss: str = "l2"                                      # "l2" (paper) or "l2+log" (metrics.thickness_loss); an uncertainty head trains its NLL
    object_loss: float = 0.0                              # weight of the object head's cross-entropy (model.py object_classes); 0: no head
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
    num_workers: int | None = None                        # DataLoader workers; None: 2 on CUDA, spare cores on the CPU
    seed: int = 0
    device: str = "auto"                                  # "auto" (CUDA if available), "cpu", "cuda", "cuda:1"
    threads: int | None = None                            # torch intra-op CPU threads (None: torch's, one per core)
    amp: bool = True                                      # mixed precision, CUDA only
    channels_last: bool | None = None                     # NHWC tensors; None: on the CPU where oneDNN runs them
    cpu_bf16: bool = False                                # bfloat16 autocast on a CPU that has bf16 kernels
    imagenet_norm: bool = False                           # ImageNet-normalise RGB (rgbd)
    inpaint: bool = False                                 # fill training and val depth holes as evaluate/predict do
    progress: bool = True                                 # tqdm bars

    #: Counts that must be at least 1 when given: a batch of 0 crops would allocate nothing and never step.
    POSITIVE: ClassVar[tuple[str, ...]] = ("epochs", "batch_size", "steps_per_epoch", "max_steps", "val_batches",
                                           "read_block")

    def __post_init__(self):
        if (isinstance(self.object_loss, bool) or not isinstance(self.object_loss, (int, float))
                or not math.isfinite(self.object_loss) or self.object_loss < 0):
            raise ValueError(f"train config: field 'object_loss' (--object-loss): must be a number of at least 0, "
                             f"got {self.object_loss!r}")
        for name in self.POSITIVE:
            value = getattr(self, name, None)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ValueError(f"train config: field '{name}' (--{name.replace('_', '-')}): must be an integer "
                                 f"of at least 1, got {value!r}")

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


def step_budget(config: TrainConfig, batches_per_epoch: int) -> int:
    """The run's budget: how many optimiser steps it takes, whichever of its limits ends first.

    Parameters
    ----------
    config
        Its ``epochs``, ``steps_per_epoch`` and ``max_steps`` are the limits.
    batches_per_epoch
        Batches in one pass over the training split; ``config.steps_per_epoch`` caps it.

    Returns
    -------
    int
        ``min(max_steps, epochs * min(batches_per_epoch, steps_per_epoch))``, the absent limits left out. The
        learning-rate schedule, warm-up, the loop and the progress bars are all laid over this one number, and
        the checkpoint records it; early stopping can only end a run sooner.
    """
    per_epoch = batches_per_epoch if config.steps_per_epoch is None else min(batches_per_epoch, config.steps_per_epoch)
    total = config.epochs * max(per_epoch, 0)
    return max(total if config.max_steps is None else min(total, config.max_steps), 0)


def warmup_steps(config: TrainConfig, budget: int) -> int:
    """Warm-up steps that fit the budget: ``config.warmup_steps``, at most half the budget, so the schedule still
    has room to decay to its floor by the last step."""
    return max(min(config.warmup_steps, budget // 2), 0)


def learning_rate(config: TrainConfig, step: int, steps_per_epoch: int) -> float:
    """The learning rate of optimiser step ``step`` (0-based): a pure function of the step and the budget, so a
    resumed run with the same budget continues the same schedule.

    Parameters
    ----------
    config
        The schedule's fields, and the limits of :func:`step_budget`.
    step
        0-based optimiser step.
    steps_per_epoch
        Batches per epoch, as :func:`step_budget` takes them.

    Returns
    -------
    float
        After a linear warm-up (:func:`warmup_steps`), the schedule runs over the rest of the budget and the
        budget's last step has its floor: ``cosine`` decays to ``lr_min_factor * lr``; ``step`` is the staircase
        an ``epochs``-long run would climb down (times ``lr_step_gamma`` every ``lr_step_epochs`` epochs), laid
        over the budget, so its floor is ``lr * lr_step_gamma ** (ceil(epochs / lr_step_epochs) - 1)``;
        ``constant`` stays at ``lr``. Steps past the budget keep the floor.
    """
    if config.lr_schedule not in LR_SCHEDULES:
        raise ValueError(f"train config: field 'lr_schedule' must be one of {LR_SCHEDULES}, got {config.lr_schedule!r}")
    lr = config.lr
    budget = step_budget(config, steps_per_epoch)
    warmup = warmup_steps(config, budget)
    if warmup and step < warmup:
        return lr * (step + 1) / warmup
    if config.lr_schedule == "constant":
        return lr
    # 0 at the first step after warm-up, 1 at the budget's last step (and after it).
    span = budget - 1 - warmup
    frac = 1.0 if span <= 0 else min(max(step - warmup, 0) / span, 1.0)
    if config.lr_schedule == "cosine":
        return lr * (config.lr_min_factor + (1 - config.lr_min_factor) * 0.5 * (1 + math.cos(math.pi * frac)))
    every = max(config.lr_step_epochs, 1)
    drops = -(-max(config.epochs, 1) // every) - 1
    return lr * config.lr_step_gamma ** min(int(frac * config.epochs / every), drops)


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


def cpu_bf16_supported() -> bool:
    """Whether this CPU runs oneDNN's bfloat16 kernels natively (AVX-512 BF16, AMX): elsewhere torch emulates
    them, slower than float32."""
    try:
        return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


@dataclass
class StepSpeed:
    """How the training step runs, resolved from a config and a device (see :func:`resolve_speed`)."""

    device: torch.device
    threads: int
    cpus: int
    channels_last: bool
    autocast_dtype: torch.dtype | None                    # None: float32 throughout
    workers: int                                          # DataLoader worker processes

    def describe(self) -> str:
        """One line for the start of a run's log."""
        where = (f"cpu, {self.threads} thread{'s' * (self.threads != 1)} of {self.cpus} CPUs"
                 if self.device.type == "cpu" else str(self.device))
        precision = {None: "float32", torch.float16: "float16 autocast",
                     torch.bfloat16: "bfloat16 autocast"}[self.autocast_dtype]
        return (f"{where}, {precision}" + (", channels_last" if self.channels_last else "")
                + f", {self.workers} loader worker{'s' * (self.workers != 1)}")


def resolve_speed(config: TrainConfig, device: torch.device) -> StepSpeed:
    """Threads, memory format and autocast of the training step on ``device``.

    Threads: ``config.threads``, else torch's count (one per core this process may use, unless ``OMP_NUM_THREADS``
    or an earlier ``torch.set_num_threads`` chose fewer). ``channels_last`` (None) is on for the CPU when oneDNN is
    there: its NHWC convolutions ran a ResNet-18 step about 1.4x faster than NCHW with the same losses
    (BENCHMARKS.md); CUDA keeps NCHW. ``cpu_bf16`` is opt-in because bfloat16 moves losses by about 1e-3
    relative, beyond float32 noise, and is refused (with a warning) on a CPU without native bf16 kernels.
    Loader workers: ``config.num_workers``, else 2 beside a GPU and on the CPU only the cores the step's threads
    leave free: a worker on a core the step computes on slowed a ResNet-18 step 1.6x (BENCHMARKS.md), while
    reading a batch in-process costs about 1 % of the step.
    """
    if config.threads:
        torch.set_num_threads(config.threads)
    cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    on_cpu = device.type == "cpu"
    channels_last = (on_cpu and torch.backends.mkldnn.is_available()) if config.channels_last is None \
        else bool(config.channels_last)
    dtype = torch.float16 if _amp_enabled(config, device) else None
    if config.cpu_bf16 and on_cpu:
        if cpu_bf16_supported():
            dtype = torch.bfloat16
        else:
            warnings.warn("train config: cpu_bf16 asked for, but this CPU has no native bfloat16 kernels "
                          "(torch.ops.mkldnn._is_mkldnn_bf16_supported() is False); training in float32",
                          stacklevel=3)
    threads = torch.get_num_threads()
    workers = config.num_workers if config.num_workers is not None else (
        max(cpus - threads, 0) if on_cpu else 2)
    return StepSpeed(device, threads, cpus, channels_last, dtype, workers)


def _budget_words(config: TrainConfig, per_epoch: int) -> str:
    """The limits a budget came from, for the log: ``min(max_steps 400, 40 epochs x 30 steps)``."""
    epochs = f"{config.epochs} epoch{'s' * (config.epochs != 1)} x {per_epoch} steps"
    return f"min(max_steps {config.max_steps}, {epochs})" if config.max_steps is not None else epochs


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
    ``epochs``, ``max_steps``, ``num_workers``, ``device``, ``threads``, ``progress``, ``val_batches``,
    ``channels_last``), which come from ``config``, and ``data``/``val_data`` when ``config`` gives them (moved
    folders).

    The run takes :func:`step_budget` optimiser steps (early stopping may end it sooner); the checkpoint records
    the budget under ``budget``. A resume with the same ``epochs`` and ``max_steps`` continues the same schedule;
    raising either lays the schedule of the steps still to come over the new budget (with a warning).
    """
    from tqdm import tqdm

    config = dataclasses.replace(config)  # resolved fields are filled in below; leave the caller's object alone
    out = Path(config.out)
    last_path, best_path = out / "last.pt", out / "best.pt"
    if resume:
        state = ckpt_io.load(last_path)
        stored = TrainConfig.from_dict(state["config"])
        for key in ("out", "epochs", "max_steps", "num_workers", "device", "threads", "progress", "val_batches",
                    "channels_last"):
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
    speed = resolve_speed(config, device)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True  # fixed crop-sized inputs: let cuDNN pick its fastest kernels once
    seed_everything(config.seed)

    init = ckpt_io.load(config.init_from) if (config.init_from and not resume) else None
    arch = dict(init["model_config"]) if init else {}
    inputs = config.inputs or arch.get("inputs", "ds")
    if config.scale_input and not is_scaled(inputs):
        # A preset's scale_input (small-data) meets any layout; only the "+scale" ones carry a pixel size.
        warnings.warn(f"train config: scale_input applies to the '+scale' layouts only; inputs {inputs!r} has no "
                      f"pixel size, so it is off", stacklevel=2)
        config.scale_input = False
    for key, default in (("backbone", "resnet50"), ("inputs", "ds"), ("decoder", "plain"), ("crop_gain", False),
                         ("scale_input", False)):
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
    if config.loss not in LOSSES:  # (an uncertainty head trains its negative log-likelihood whatever it says)
        raise ValueError(f"train config: field 'loss' must be one of {LOSSES}, got {config.loss!r}")

    train_ds = ShardDataset(config.data, "train", config.inputs, imagenet_norm=config.imagenet_norm,
                            inpaint=config.inpaint, augment=augment, augment_seed=config.seed, mask_input=config.mask_input,
                            object_labels=config.object_loss > 0)
    val_ds = ShardDataset(config.val_data or config.data, "val", config.inputs, imagenet_norm=config.imagenet_norm,
                          inpaint=config.inpaint, mask_input=config.mask_input)
    if len(train_ds) == 0:
        raise ValueError(f"{config.data}: no samples in the 'train' split")
    if len(val_ds) == 0:
        warnings.warn(f"{config.val_data or config.data}: no samples in the 'val' split; validation metrics are "
                      f"NaN and best.pt simply follows last.pt", stacklevel=2)
    # The object head's classes are the training folders' objects; a fine-tuning run's head starts afresh.
    object_classes = len(train_ds.object_names) if config.object_loss > 0 else 0
    model = XSectionNet(config.backbone, config.inputs, pretrained=None if (init or resume) else config.pretrained,
                        decoder_channels=config.decoder_channels, decoder=config.decoder,
                        uncertainty=config.uncertainty, crop_gain=bool(config.crop_gain),
                        object_classes=object_classes, scale_input=bool(config.scale_input))
    if init:
        # A fine-tuning run may add an uncertainty head to a checkpoint without one: the head's extra output
        # channel then starts from this model's fresh initialisation.
        own = model.state_dict()
        for k, v in init["model"].items():
            if k in own and own[k].shape != v.shape and k.startswith("decoder.4.conv2"):
                own[k][: v.shape[0]] = v
                init["model"][k] = own[k]
    if init:
        weights = {k: v for k, v in init["model"].items() if not k.startswith("object_head.")}
        missing, unexpected = model.load_state_dict(weights, strict=False)
        missing = [k for k in missing if not k.startswith("object_head.")]
        if missing or unexpected:
            raise ValueError(f"init_from {config.init_from}: weights do not fit the network (missing {missing}, "
                             f"unexpected {unexpected})")
    config.decoder_channels = list(model.decoder_channels)
    model.to(device)
    if speed.channels_last:
        model.to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    scaler = torch.amp.GradScaler("cuda", enabled=amp)


    # The budget is fixed before the first step: the schedule of step k must not depend on where a run resumed.
    per_epoch = EpochBatchSampler(len(train_ds), config.batch_size, max_batches=config.steps_per_epoch).num_batches()
    budget = step_budget(config, per_epoch)
    warmup = warmup_steps(config, budget)
    if warmup < config.warmup_steps:
        warnings.warn(f"train config: warmup_steps {config.warmup_steps} does not fit a budget of {budget} steps; "
                      f"warming up over {warmup} (half the budget)", stacklevel=2)
    budget_record = {"steps": budget, "batches_per_epoch": per_epoch, "warmup_steps": warmup, "epochs": config.epochs,
                     "max_steps": config.max_steps, "steps_per_epoch": config.steps_per_epoch}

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
        before = (state.get("budget") or {}).get("steps")
        if before is not None and before != budget and (config.lr_schedule != "constant" or warmup):
            warnings.warn(f"{last_path}: the run's budget changes from {before} to {budget} steps, so the "
                          f"{config.lr_schedule} learning-rate schedule of the steps still to come is laid over "
                          f"{budget}", stacklevel=2)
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
                "weights_source": weights_source, "budget": budget_record}

    last_val: dict = {}
    bad_steps = 0
    stopped_early = False
    budget_epochs = -(-budget // max(per_epoch, 1))
    print(f"train: {budget} steps ({_budget_words(config, per_epoch)}), {config.lr_schedule} lr {config.lr:g}"
          + (f" after {warmup} warm-up steps" if warmup else "") + f"; {speed.describe()}", flush=True)
    while step < budget and epoch < config.epochs:
        if config.early_stopping and stale_epochs >= config.early_stopping:
            stopped_early = True
            break
        sampler = EpochBatchSampler(len(train_ds), config.batch_size, config.seed, epoch,
                                    start_batch=batch_in_epoch, max_batches=config.steps_per_epoch,
                                    block=config.read_block)
        train_ds.epoch = epoch  # augmentation draws follow (seed, epoch, indices), as the batch order does
        loader = make_loader(train_ds, sampler, num_workers=speed.workers,
                             seed=config.seed * 100_003 + epoch, pin_memory=device.type == "cuda")
        model.train()
        t0, loss_sum, loss_n = time.time(), 0.0, 0
        bar = tqdm(loader, desc=f"epoch {epoch + 1}/{budget_epochs}", leave=False, disable=not config.progress,
                   initial=batch_in_epoch, total=min(sampler.num_batches(), batch_in_epoch + budget - step))
        for batch in bar:
            x, t, m = (v.to(device, non_blocking=True) for v in batch[:3])
            if speed.channels_last:
                x = x.contiguous(memory_format=torch.channels_last)
            for group in opt.param_groups:
                group["lr"] = learning_rate(config, step, per_epoch)
            with torch.autocast(device.type, dtype=speed.autocast_dtype or torch.float16,
                                enabled=speed.autocast_dtype is not None):
                p, s, logits = model.forward_train(x)
            # The loss itself in float32.
            loss = (nll_loss(p.float(), s.float(), t, m, config.uncertainty) if config.uncertainty
                    else thickness_loss(p.float(), t, m, config.loss, baseline))
            if logits is not None:
                labels = batch[3].to(device, non_blocking=True)
                if bool((labels >= 0).any()):  # (a batch of unnamed objects only would make the mean NaN)
                    loss = loss + config.object_loss * torch.nn.functional.cross_entropy(
                        logits.float(), labels, ignore_index=-1)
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
            if step >= budget:
                break
        bar.close()
        epoch_done = batch_in_epoch >= sampler.num_batches()

        val_loader = make_loader(val_ds, batch_size=config.batch_size, num_workers=speed.workers,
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
            "step": step, "budget_steps": budget, "epoch": epoch, "best_val_loss": best, "val": last_val,
            "stopped_early": stopped_early,
            "train_mean_thickness": baseline, "seconds": run_seconds}
