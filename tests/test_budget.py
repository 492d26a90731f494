"""One budget of optimiser steps: ``max_steps``, ``epochs`` and ``steps_per_epoch`` give one number, and the
learning-rate schedule, warm-up, the progress bars, the checkpoint and a resumed run all follow it."""

from __future__ import annotations

import csv
import re

import pytest
from conftest import require  # noqa: E402 - skips here, fails in CI (XSECTION_REQUIRE_ALL) without torch

torch = require("torch", "pip install -e '.[train]'")
require("torchvision", "pip install -e '.[train]'")

from torch.optim.optimizer import register_optimizer_step_post_hook  # noqa: E402

from xsection_toolkit.trainer import checkpoint as ckpt_io  # noqa: E402
from xsection_toolkit.trainer.cli import main as cli_main  # noqa: E402
from xsection_toolkit.trainer.toydata import write_toy_dataset  # noqa: E402
from xsection_toolkit.trainer.train import LR_SCHEDULES, TrainConfig, learning_rate, train  # noqa: E402

pytestmark = pytest.mark.torch

BATCHES = 30  # batches in one pass over the training split, for the schedule-only tests


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One intra-op thread: two spin-wait for each other on a shared 2-core machine (see test_trainer.py)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    """16 training crops (4 batches of 4 per epoch) and 4 validation crops."""
    root = tmp_path_factory.mktemp("toy")
    return {"train": write_toy_dataset(root / "train", 2, 8, split="train"),
            "val": write_toy_dataset(root / "val", 1, 4, split="val")}


def _floor(config: TrainConfig) -> float:
    if config.lr_schedule == "cosine":
        return config.lr * config.lr_min_factor
    if config.lr_schedule == "step":
        return config.lr * config.lr_step_gamma ** (-(-config.epochs // config.lr_step_epochs) - 1)
    return config.lr


# (limits, the budget they make with 30 batches per epoch)
BUDGETS = {
    "max_steps only": ({"max_steps": 400}, 400),                      # the default 40 epochs would be 1200
    "epochs only": ({"epochs": 5}, 150),
    "both, max_steps first": ({"epochs": 5, "max_steps": 100}, 100),
    "both, epochs first": ({"epochs": 2, "max_steps": 1000}, 60),
    "steps_per_epoch": ({"epochs": 4, "steps_per_epoch": 10}, 40),
    "all three": ({"epochs": 4, "steps_per_epoch": 10, "max_steps": 25}, 25),
}


@pytest.mark.parametrize("case", sorted(BUDGETS))
def test_the_last_step_of_the_budget_has_the_schedules_floor(case):
    limits, budget = BUDGETS[case]
    for schedule in LR_SCHEDULES:
        config = TrainConfig(lr=1e-3, lr_schedule=schedule, lr_step_epochs=2, warmup_steps=5, **limits)
        lrs = [learning_rate(config, s, BATCHES) for s in range(budget + 3)]
        floor = _floor(config)
        assert lrs[budget - 1] == pytest.approx(floor, rel=1e-9), (schedule, lrs[budget - 2:])
        assert lrs[budget:] == pytest.approx([floor] * 3, rel=1e-9), schedule  # past the budget: the floor
        assert max(lrs) == pytest.approx(config.lr), schedule                  # the warm-up reaches the peak
        after = lrs[5:budget]
        assert all(a >= b for a, b in zip(after, after[1:])), schedule        # and it only decays after
        if schedule == "cosine":
            assert lrs[budget - 2] > floor * (1 + 1e-6)                       # it reaches the floor at the end


@pytest.mark.parametrize("warmup, budget", [(50, 40), (40, 40), (1, 2), (5, 100)])
def test_warm_up_fits_inside_the_budget(warmup, budget):
    config = TrainConfig(lr=1e-3, lr_schedule="cosine", warmup_steps=warmup, max_steps=budget)
    lrs = [learning_rate(config, s, BATCHES) for s in range(budget)]
    peak = lrs.index(max(lrs))
    assert lrs[peak] == pytest.approx(config.lr)
    assert peak == min(warmup, budget // 2) - 1  # warm-up takes at most half the budget
    assert all(a < b for a, b in zip(lrs[:peak + 1], lrs[1:peak + 1]))
    assert lrs[-1] == pytest.approx(config.lr * config.lr_min_factor, rel=1e-9)


def _cfg(toy, out, **kw) -> TrainConfig:
    base = dict(data=[str(toy["train"])], val_data=[str(toy["val"])], out=str(out), backbone="resnet18",
                inputs="ds", pretrained=None, batch_size=4, lr=1e-3, lr_schedule="cosine", warmup_steps=2,
                num_workers=0, progress=False, device="cpu")
    return TrainConfig(**{**base, **kw})


@pytest.fixture
def lr_log():
    """The learning rate of every optimiser step taken while the test runs, as the optimiser saw it."""
    lrs: list[float] = []

    def record(opt, args, kwargs):
        lrs.append(opt.param_groups[0]["lr"])
        if len(lrs) > 40:  # a run far past its budget: stop it rather than train on
            raise RuntimeError(f"more than 40 optimiser steps: {lrs[:12]}...")

    hook = register_optimizer_step_post_hook(record)
    yield lrs
    hook.remove()


def test_a_run_spends_its_budget_and_the_checkpoint_records_it(toy, tmp_path, lr_log, capsys):
    # 1000 epochs of 4 steps, capped at 6: the schedule, the bars and the checkpoint say 6, not 4000.
    summary = train(_cfg(toy, tmp_path / "run", epochs=1000, max_steps=6, progress=True))
    floor = 1e-3 * 0.01
    assert summary["step"] == summary["budget_steps"] == 6 and len(lr_log) == 6
    assert lr_log[1] == pytest.approx(1e-3) and lr_log[-1] == pytest.approx(floor, rel=1e-9)
    with open(tmp_path / "run" / "metrics.csv", newline="") as fh:
        assert float(list(csv.DictReader(fh))[-1]["lr"]) == pytest.approx(floor, rel=1e-5)
    ck = ckpt_io.load(tmp_path / "run" / "last.pt")
    assert ck["budget"] == {"steps": 6, "batches_per_epoch": 4, "warmup_steps": 2, "epochs": 1000, "max_steps": 6,
                            "steps_per_epoch": None}
    captured = capsys.readouterr()
    assert "train: 6 steps (min(max_steps 6, 1000 epochs x 4 steps))" in captured.out
    assert re.search(r"; cpu, \d+ threads? of \d+ CPUs, ", captured.out), captured.out  # the threads, stated
    assert "epoch 2/2" in captured.err and "/1000" not in captured.err, captured.err[-500:]


def test_a_resumed_run_continues_the_same_schedule(toy, tmp_path, lr_log, monkeypatch):
    """Stopped after its first epoch (as a killed job is) and resumed with ``xsection train --resume`` and no
    budget flags: the learning rates are step for step those of the uninterrupted run."""
    limits = dict(epochs=3, max_steps=10)                          # budget 10 (3 epochs would be 12)
    train(_cfg(toy, tmp_path / "full", **limits))
    full = list(lr_log)
    assert len(full) == 10 and full[-1] == pytest.approx(1e-5, rel=1e-9)

    del lr_log[:]
    real_save = ckpt_io.save

    def save_then_stop(path, payload):
        real_save(path, payload)
        raise KeyboardInterrupt

    monkeypatch.setattr(ckpt_io, "save", save_then_stop)
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(toy, tmp_path / "cut", **limits))
    monkeypatch.setattr(ckpt_io, "save", real_save)
    assert ckpt_io.load(tmp_path / "cut" / "last.pt")["step"] == 4
    assert lr_log == full[:4]

    del lr_log[:]
    assert cli_main(["train", "--out", str(tmp_path / "cut"), "--resume", "--no-progress", "--workers", "0"]) == 0
    assert lr_log == full[4:]
    assert ckpt_io.load(tmp_path / "cut" / "last.pt")["budget"]["steps"] == 10
