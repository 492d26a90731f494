"""Trainer benchmarks: shard loading throughput (crops/s) and training step time.

    .venv/bin/python benchmarks/bench_trainer.py                      # toy data, writes benchmarks/results/trainer.md
    .venv/bin/python benchmarks/bench_trainer.py --data DIR --out -   # a real dataset folder, print only

Loading: full passes over the train split through the trainer's own DataLoader (``make_loader``: batch 50, batch
sampler, lazily opened h5py files per worker), after one warm-up pass so the files are in the page cache. Besides
wall-clock crops/s it reports CPU seconds per 1000 crops (parent + workers), which does not depend on what else
runs on the machine: with ``P`` idle cores the ceiling is about ``P * 1000 / cpu_s_per_1000``.

Training: forward + masked L2 + backward + Adam on random batches of 50 DS crops (``CROP_SIZE``), median of the timed
steps after a warm-up step; on CUDA with mixed precision as in ``train.py``.
"""

from __future__ import annotations

import argparse
import datetime
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import cpu_model  # noqa: E402

from xsection_toolkit.dataset_spec.crop import CROP_SIZE  # noqa: E402
from xsection_toolkit.trainer.data import EpochBatchSampler, ShardDataset, make_loader  # noqa: E402
from xsection_toolkit.trainer.metrics import masked_l2  # noqa: E402
from xsection_toolkit.trainer.model import XSectionNet  # noqa: E402
from xsection_toolkit.trainer.toydata import write_toy_dataset  # noqa: E402


def cpu_seconds() -> float:
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def bench_loading(root: Path, inputs: str, workers: int, block: int, passes: int = 2) -> dict:
    ds = ShardDataset(root, "train", inputs)
    rates, cpus = [], []
    for p in range(passes + 1):                     # pass 0 warms the page cache and is not counted
        loader = make_loader(ds, EpochBatchSampler(len(ds), 50, seed=0, epoch=p, block=block), num_workers=workers)
        t0, c0, n = time.perf_counter(), cpu_seconds(), 0
        for x, t, m in loader:
            n += len(x)
        wall, cpu = time.perf_counter() - t0, cpu_seconds() - c0
        if p:
            rates.append(n / wall)
            cpus.append(1000 * cpu / n)
    ds.close()
    return {"inputs": inputs, "workers": workers, "block": block, "crops": len(ds),
            "crops_per_s": statistics.median(rates), "cpu_s_per_1000": statistics.median(cpus),
            "load": os.getloadavg()[0]}


def bench_decode(root: Path, n: int = 400) -> dict:
    """Per-core samples/s reading rgb, depth, mask, thickness one sample at a time, decoded vs raw LZF chunks."""
    import h5py

    path = sorted((root / "shards").glob("*.h5"))[0]
    names = ("rgb", "depth", "mask", "thickness")
    with h5py.File(path, "r") as h5:
        ds = [h5[k] for k in names]
        rows = np.random.default_rng(0).permutation(len(ds[0]))[:n]
        t0 = time.perf_counter()
        for r in rows:
            for d in ds:
                d[int(r)]
        decoded = n / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        for r in rows:
            for d in ds:
                d.id.read_direct_chunk((int(r),) + (0,) * (d.ndim - 1))
        raw = n / (time.perf_counter() - t0)
    return {"decoded": decoded, "raw": raw}


def bench_step(backbone: str, device: str, steps: int, threads: int | None = None) -> dict:
    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(0)
    dev = torch.device(device)
    model = XSectionNet(backbone, "ds", pretrained=None).to(dev).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-5)
    amp = dev.type == "cuda"
    scaler = torch.amp.GradScaler("cuda", enabled=amp)
    w, h = CROP_SIZE
    x = torch.randn(50, 2, h, w, device=dev)
    t = torch.rand(50, 1, h, w, device=dev) * 0.1
    m = (torch.rand(50, 1, h, w, device=dev) > 0.5).to(torch.uint8)
    times = []
    for i in range(steps + 1):
        if amp:
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        with torch.autocast(dev.type, dtype=torch.float16, enabled=amp):
            p = model(x)
        loss = masked_l2(p.float(), t, m)
        opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(opt)
        scaler.update()
        if amp:
            torch.cuda.synchronize()
        if i:
            times.append(time.perf_counter() - t0)
    return {"backbone": backbone, "device": device if dev.type == "cpu" else torch.cuda.get_device_name(dev),
            "amp": amp, "step_s": statistics.median(times), "crops_per_s": 50 / statistics.median(times),
            "steps": steps, "threads": torch.get_num_threads(), "load": os.getloadavg()[0]}


def notes(load_rows: list[dict], step_rows: list[dict], dec: dict) -> list[str]:
    out = []
    for inputs in ("ds", "rgbd"):
        best = max((r for r in load_rows if r["inputs"] == inputs and r["workers"] > 0), key=lambda r: r["crops_per_s"],
                   default=None)
        if best:
            verdict = "meets" if best["crops_per_s"] >= 2000 else "misses"
            out.append(f"- {inputs}: best with workers {best['crops_per_s']:.0f} crops/s ({best['workers']} workers, "
                       f"read block {best['block']}), which {verdict} the 2,000 crops/s target.")
    w0 = {r["inputs"]: r["cpu_s_per_1000"] for r in load_rows if r["workers"] == 0 and r["block"] == 1}
    w2 = {r["inputs"]: r["cpu_s_per_1000"] for r in load_rows if r["workers"] == 2 and r["block"] == 1}
    if w0 and w2:
        out.append("- Workers roughly double the CPU per crop (" + ", ".join(f"{k}: {w0[k]:.2f} -> {w2[k]:.2f} CPU-s/1000"
                   for k in w0 if k in w2) + "): mostly kernel time faulting in a fresh shared-memory segment for every batch (the worker writes the batch there directly, with no extra copy). On 2 cores "
                   "they pay off because the trainer process is busy with the network meanwhile; on a GPU machine "
                   "give them the spare cores.")
    out.append(f"- In-process reading is bound by HDF5's LZF decoding (one chunk per sample and field): one core "
               f"reads {dec['decoded']:.0f} samples/s (rgb, depth, mask, thickness) decoded but {dec['raw']:.0f}/s as raw "
               f"chunks. Reading consecutive rows as one slice (read block 10) saves only the per-call overhead.")
    for r in step_rows:
        if r["device"] == "cpu" and r["threads"] == max(x["threads"] for x in step_rows):
            hours = 0.9 * 86 * 2000 / r["crops_per_s"] / 3600
            out.append(f"- {r['backbone']} on this CPU: one epoch of the paper's synthetic set (86 objects x 2000 "
                       f"views, 90 % train) would take ~{hours:.1f} h; train on a GPU.")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, help="dataset folder (default: write 8 x 500 toy ellipsoid crops to a temp dir)")
    ap.add_argument("--out", default="benchmarks/results/trainer.md", help="markdown result file, '-' = print only")
    ap.add_argument("--workers", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--steps", type=int, default=3, help="timed training steps per backbone (after 1 warm-up)")
    ap.add_argument("--backbones", nargs="+", default=["resnet18", "resnet50"])
    args = ap.parse_args()

    started = datetime.datetime.now().astimezone()
    tmp = None
    if args.data is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench-trainer-")
        args.data = write_toy_dataset(Path(tmp.name) / "toy", num_shards=8, per_shard=500)
    size = sum(f.stat().st_size for f in (args.data / "shards").glob("*.h5"))

    load_rows = []
    for inputs in ("ds", "rgbd"):
        for workers in args.workers:
            for block in (1, 10):
                r = bench_loading(args.data, inputs, workers, block)
                load_rows.append(r)
                print(f"load {inputs:4s} workers={workers} block={block:2d}: {r['crops_per_s']:7.0f} crops/s, "
                      f"{r['cpu_s_per_1000']:.3f} CPU-s/1000 crops (load avg {r['load']:.2f})", flush=True)
    dec = bench_decode(args.data)
    print(f"decode: {dec['decoded']:.0f} samples/s decoded vs {dec['raw']:.0f} raw chunks (4 fields, one core)")
    step_rows = []
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    default_threads = torch.get_num_threads()
    for device in devices:
        for bb in args.backbones:
            for threads in sorted({1, default_threads}) if device == "cpu" else [default_threads]:
                r = bench_step(bb, device, args.steps if device == "cpu" else 20, threads)
                step_rows.append(r)
                print(f"step {bb} {r['device']} threads={r['threads']}: {r['step_s']:.3f} s/step "
                      f"({r['crops_per_s']:.1f} crops/s, load avg {r['load']:.2f})", flush=True)
    torch.set_num_threads(default_threads)

    lines = [
        "# Trainer benchmarks",
        "",
        f"- date: {started:%Y-%m-%d %H:%M %Z}",
        f"- machine: {os.cpu_count()} CPUs (nproc {len(os.sched_getaffinity(0))}), {cpu_model()}; "
        f"torch {torch.__version__}, {torch.get_num_threads()} intra-op threads"
        + (f"; GPU {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else "; no GPU"),
        f"- command: `{' '.join([os.path.relpath(sys.executable), *sys.argv])}`",
        f"- data: {f'toy ellipsoid crops (8 shards x 500, {CROP_SIZE[1]}x{CROP_SIZE[0]}, LZF)' if tmp else args.data}, "
        f"{load_rows[0]['crops']} train crops, {size / 2**20:.0f} MiB of shards",
        "- the machine was shared with other jobs while this ran: the load average column says how busy it was; "
        "CPU-s per 1000 crops depends on it much less",
        "",
        "## Data loading (DataLoader, batch 50, train split, page cache warm)",
        "",
        "| inputs | workers | read block | crops/s (wall) | CPU-s / 1000 crops | load avg |",
        "|---|---|---|---|---|---|",
        *[f"| {r['inputs']} | {r['workers']} | {r['block']} | {r['crops_per_s']:.0f} | {r['cpu_s_per_1000']:.3f} | "
          f"{r['load']:.2f} |" for r in load_rows],
        "",
        f"## Training step (batch 50, DS input 2x{CROP_SIZE[1]}x{CROP_SIZE[0]}, forward + loss + backward + Adam)",
        "",
        "| backbone | device | threads | AMP | s / step | crops/s | load avg |",
        "|---|---|---|---|---|---|---|",
        *[f"| {r['backbone']} | {r['device']} | {r['threads']} | {'yes' if r['amp'] else 'no'} | {r['step_s']:.3f} | "
          f"{r['crops_per_s']:.1f} | {r['load']:.2f} |" for r in step_rows],
        "",
        "## Notes",
        "",
        *notes(load_rows, step_rows, dec),
        "",
    ]
    text = "\n".join(lines)
    if args.out == "-":
        print(text)
    else:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
        print(f"wrote {args.out}")
    if tmp:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
