"""Training steps per second on this machine through the trainer's own loop, settings side by side.

    .venv/bin/python benchmarks/bench_train_speed.py                          # ResNet-18, batch 16, toy data
    .venv/bin/python benchmarks/bench_train_speed.py --batch 50 --steps 20 --rounds 2

Each variant is a real ``train()`` run (data loading, the step, Adam) on the same toy crops with the same seed;
the variants alternate within each round, so a machine shared with other jobs slows them alike. Steps/s counts
the optimiser steps after ``--warmup`` untimed ones, from a global optimiser step hook, inside one epoch (no
validation in the timed window). The last train loss of each variant is printed beside ``before``'s, so a
setting that changes results more than float noise shows.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch.optim.optimizer import register_optimizer_step_post_hook

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from xsection_toolkit.trainer.toydata import write_toy_dataset  # noqa: E402
from xsection_toolkit.trainer.train import TrainConfig, train  # noqa: E402

# "before": the trainer as it ran until the speed work (NCHW, float32, 2 loader workers); the others change one
# thing at a time from the new defaults.
VARIANTS = {
    "before": {"channels_last": False, "num_workers": 2},
    "after": {},
    "after-w0": {"num_workers": 0},
    "after-w1": {"num_workers": 1},
    "after-bf16": {"cpu_bf16": True},
}


def run_variant(name: str, data: Path, out: Path, batch: int, steps: int, warmup: int, backbone: str) -> dict:
    stamps: list[float] = []
    hook = register_optimizer_step_post_hook(lambda *a: stamps.append(time.perf_counter()))
    try:
        config = TrainConfig(data=[str(data)], out=str(out), backbone=backbone, inputs="ds", pretrained=None,
                             epochs=1, max_steps=warmup + steps, batch_size=batch, lr=1e-4, val_batches=1,
                             progress=False, seed=0, **VARIANTS[name])
        train(config, overwrite=True)
    finally:
        hook.remove()
    timed = stamps[warmup - 1:]                       # from the end of the last warm-up step
    with open(out / "metrics.csv", newline="") as fh:
        loss = float(list(csv.DictReader(fh))[-1]["train_loss"])
    return {"steps_per_s": (len(timed) - 1) / (timed[-1] - timed[0]), "train_loss": loss}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--steps", type=int, default=20, help="timed steps per run, after --warmup")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--backbone", default="resnet18")
    ap.add_argument("--variants", nargs="+", default=["before", "after"], choices=sorted(VARIANTS))
    args = ap.parse_args()

    started = datetime.datetime.now().astimezone()
    with tempfile.TemporaryDirectory(prefix="bench-train-speed-") as tmp:
        need = args.batch * (args.warmup + args.steps + 1)
        data = write_toy_dataset(Path(tmp) / "toy", num_shards=2, per_shard=-(-need // 2) + 10, val_every=10)
        results: dict[str, list[dict]] = {v: [] for v in args.variants}
        for r in range(args.rounds):
            for v in args.variants:
                res = run_variant(v, data, Path(tmp) / f"run-{v}", args.batch, args.steps, args.warmup, args.backbone)
                results[v].append(res)
                print(f"round {r + 1} {v}: {res['steps_per_s']:.3f} steps/s, last train loss {res['train_loss']:.6g} "
                      f"(load avg {os.getloadavg()[0]:.2f})", flush=True)
    base = statistics.median(x["steps_per_s"] for x in results[args.variants[0]])
    print(f"\n{started:%Y-%m-%d %H:%M %Z}, {args.backbone}, batch {args.batch}, {args.steps} timed steps x "
          f"{args.rounds} round(s), torch {torch.__version__}, {torch.get_num_threads()} threads")
    for v, rs in results.items():
        sps = statistics.median(x["steps_per_s"] for x in rs)
        dloss = abs(rs[0]["train_loss"] - results[args.variants[0]][0]["train_loss"])
        print(f"{v:12s} {sps:.3f} steps/s  x{sps / base:.2f}  |train loss - {args.variants[0]}'s| {dloss:.2g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
