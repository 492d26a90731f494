"""``--workers 2`` with 1 Cycles thread each against one worker with 2 threads, on the default config.

Both layouts render the same small dataset (the default config, ``--views`` views per object) into fresh
folders through ``pipelines.synthetic.run``; the runs alternate A, B, A, B, ... so the load of other
processes falls on both alike. Wall time includes starting the worker processes and their Blender sessions,
as ``make dataset`` pays it.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402

from xsection_toolkit.dataset_spec.config import load_config  # noqa: E402
from xsection_toolkit.pipelines import synthetic  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--views", type=int, default=4, help="views per object")
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    cores = os.cpu_count() or 1
    config = load_config(ROOT / "configs/default.yaml", {"views_per_object": args.views, "samples_per_shard": 4})
    layouts = {f"{cores} workers x 1 thread": (cores, 1), f"1 worker x {cores} threads": (1, cores)}
    rates: dict[str, list[float]] = {k: [] for k in layouts}
    with tempfile.TemporaryDirectory(prefix="xsection-workers-") as tmp:
        for r in range(args.rounds):
            for name, (workers, threads) in layouts.items():
                cfg = {**config, "render": {**config["render"], "threads": threads}}
                report = synthetic.run(cfg, Path(tmp) / f"{r}-{workers}", workers=workers, progress=False)
                rates[name].append(report["crops_per_s"])
                print(f"round {r}: {name}: {report['crops_per_s']:.2f} crops/s ({report['wall_s']:.0f} s)", flush=True)
    n = len(synthetic.SyntheticDataset(config).objects) * args.views
    base = list(layouts)[1]
    rows = [f"Default config, {n} crops per run, {args.rounds} rounds alternating the layouts; crops/s of each run "
            "(wall time with process and Blender start).", "",
            "| layout | crops/s per round | mean | vs 1 worker |", "|---|---|---|---|"]
    for name, rs in rates.items():
        mean = sum(rs) / len(rs)
        rows.append(f"| {name} | {', '.join(f'{x:.2f}' for x in rs)} | {mean:.2f} | "
                    f"{mean / (sum(rates[base]) / len(rates[base])):.2f}x |")
    write_result("workers", "Processes against threads (default config)", rows)


if __name__ == "__main__":
    main()
