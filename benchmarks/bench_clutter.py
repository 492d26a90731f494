"""Crops per second of the default config with and without clutter, side by side in one Blender session.

Renders samples of ``--config`` (default configs/default.yaml) with its clutter section off and on (or, with
``--clutter-config``, that config as the cluttered variant) through ``pipelines.sample.render_sample``
(plan, clutter placement, render, composite, crop: what ``make dataset`` does per crop), alternating the two
sample by sample (ABAB, then BABA) so the load of other processes falls on both alike. Reports crops/s of each,
the throughput cost of clutter (the 30 % rule for turning it on in configs/default.yaml, issue 15), the time per
stage and the measured occluded fractions against the configured range.

``python benchmarks/bench_clutter.py --samples 32`` (results/clutter.md);
``python benchmarks/bench_clutter.py --samples 16 --clutter-config configs/clutter.yaml --name clutter_plane``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        x, y = a.get(k), b.get(k)
        if isinstance(x, dict) and isinstance(y, dict) and k not in ("objects", "background"):
            out += _differences(x, y, f"{prefix}{k}.")
        elif x != y and k != "name":
            out.append(f"`{prefix}{k}`: {x} -> {y}")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(ROOT / "configs/default.yaml"))
    p.add_argument("--clutter-config", default=None, help="config of the cluttered variant (default: --config with "
                   "clutter.enabled true)")
    p.add_argument("--samples", type=int, default=12, help="samples of each variant (default 12)")
    p.add_argument("--threads", type=int, default=None, help="Cycles threads (default: all cores)")
    p.add_argument("--device", default="cpu", help="Cycles device (default cpu)")
    p.add_argument("--name", default="clutter", help="result file name under benchmarks/results/")
    args = p.parse_args(argv)

    from xsection_toolkit.blender_addon.renderer import BlenderRenderer
    from xsection_toolkit.dataset_spec.config import load_config
    from xsection_toolkit.pipelines.sample import render_sample
    from xsection_toolkit.pipelines.synthetic import SyntheticDataset

    configs = {"without": load_config(args.config, {"clutter": {"enabled": False}}),
               "with": load_config(args.clutter_config or args.config,
                                   None if args.clutter_config else {"clutter": {"enabled": True}})}
    datasets = {k: SyntheticDataset(c) for k, c in configs.items()}
    n = min(args.samples, *(d.num_samples for d in datasets.values()))
    stats = {k: defaultdict(float) for k in datasets}
    seconds = {k: [] for k in datasets}
    occluded, visible = [], {k: [] for k in datasets}
    with BlenderRenderer(threads=args.threads, device=args.device) as renderer:
        for name, ds in datasets.items():  # warm-up: mesh caches, stable poses, background cache, first render
            render_sample(ds, renderer, 0, defaultdict(float))
        for i in range(n):
            order = ["without", "with"] if (i // 2) % 2 == 0 else ["with", "without"]
            for name in order:
                t = time.perf_counter()
                s = render_sample(datasets[name], renderer, i, stats[name])
                seconds[name].append(time.perf_counter() - t)
                visible[name].append(int(s["visible_px"]))
                if name == "with":
                    occluded.append(float(s["occluded_fraction"]))
        device = renderer.render_device
    rate = {k: len(v) / sum(v) for k, v in seconds.items()}
    cost = 1.0 - rate["with"] / rate["without"]
    lo, hi = configs["with"]["clutter"]["occlusion"]
    occ = np.array(occluded)
    def shown(path: str) -> str:
        p = Path(path).resolve()
        return str(p.relative_to(ROOT)) if p.is_relative_to(ROOT) else p.name

    lines = [f"- configs: `{shown(args.config)}` with clutter off (without) and `{shown(args.clutter_config or args.config)}` "
             f"with clutter on (with); they differ in "
             + "; ".join(_differences(configs["without"], configs["with"])),
             f"- {n} samples of each, alternated ABAB/BABA in one warm Blender session; device {device}", "",
             "| variant | crops/s | s/crop (median) | visible px (median) |", "|---|---|---|---|"]
    for k in ("without", "with"):
        lines.append(f"| {k} clutter | {rate[k]:.3f} | {np.median(seconds[k]):.3f} | {np.median(visible[k]):.0f} |")
    lines += ["", f"Throughput cost of clutter: **{100 * cost:.1f} %** ({'within' if cost <= 0.30 else 'over'} the 30 % "
              f"that allows it on by default).", "",
              f"Measured occluded fraction (configured range [{lo}, {hi}]): median {np.median(occ):.2f}, "
              f"min {occ.min():.2f}, max {occ.max():.2f}; {100 * np.mean((occ >= lo) & (occ <= hi)):.0f} % of "
              f"samples in range.", "", "Seconds per crop by stage:", "",
              "| stage | without | with |", "|---|---|---|"]
    for stage in sorted(set(stats["without"]) | set(stats["with"])):
        lines.append(f"| {stage} | {stats['without'].get(stage, 0.0) / n:.3f} | {stats['with'].get(stage, 0.0) / n:.3f} |")
    write_result(args.name, "Clutter throughput: the default config with and without distractors", lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
