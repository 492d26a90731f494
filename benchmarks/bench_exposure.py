"""Clipped RGB pixels per crop, before and after the per-sample exposure, for each config, side by side.

Renders ``--crops`` crops of each config through ``pipelines.sample.render_sample`` (what ``make dataset`` does
per crop), spread evenly over its samples, twice in one Blender session, alternating sample by sample: with
``lights.exposure: none`` (the drawn watts as they are: the lighting of the tree before the exposure, the same
plans and pixels) and with the config's own exposure (``auto``). Reports per config and variant the fraction
of a crop's pixels at 255 in any channel (``pipelines/dataset_preview.py``, clipped_fraction; the target of
issue 27: median at most 2 %), its mean and 90th percentile, the crops' brightness (mean sRGB value of the
target's pixels: median and the 10-90 % range across crops), which the exposure must keep varied, and crops/s
(the exposure is drawn in the plan, so it should cost nothing).

``nice -n 5 python benchmarks/bench_exposure.py --crops 50`` (results/exposure.md).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
VARIANTS = {"before (exposure none)": {"lights": {"exposure": "none"}}, "after (exposure auto)": None}


def measure(config_path: Path, crops: int, renderer) -> dict:
    """Per variant: per-crop clipped fractions (N,), target brightness (N,) and render seconds (N,) of ``crops``
    samples of a config, the variants alternating sample by sample (ABAB, then BABA) so that the load of other
    processes falls on both alike."""
    from xsection_toolkit.dataset_spec.config import load_config
    from xsection_toolkit.pipelines.dataset_preview import clipped_fraction
    from xsection_toolkit.pipelines.sample import render_sample
    from xsection_toolkit.pipelines.synthetic import SyntheticDataset

    datasets = {name: SyntheticDataset(load_config(config_path, ov)) for name, ov in VARIANTS.items()}
    n = min(d.num_samples for d in datasets.values())
    out = {name: {"clipped": [], "value": [], "seconds": []} for name in datasets}
    for ds in datasets.values():  # warm-up: mesh caches, stable poses, background cache, first render
        render_sample(ds, renderer, n - 1, defaultdict(float))
    indices = np.linspace(0, n - 2, min(crops, n - 1)).round().astype(int)
    for k, i in enumerate(tqdm(indices, desc=config_path.name)):
        names = list(datasets) if (k // 2) % 2 == 0 else list(datasets)[::-1]
        for name in names:
            t = time.perf_counter()
            s = render_sample(datasets[name], renderer, int(i), defaultdict(float))
            out[name]["seconds"].append(time.perf_counter() - t)
            out[name]["clipped"].append(float(clipped_fraction(s["rgb"][None])[0]))
            m = s["mask"] > 0
            out[name]["value"].append(float(s["rgb"][m].mean()) if m.any() else np.nan)
    return {name: {k: np.array(v) for k, v in r.items()} for name, r in out.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--configs", nargs="+", default=[str(ROOT / "configs/default.yaml"),
                                                    str(ROOT / "configs/clutter.yaml")])
    p.add_argument("--crops", type=int, default=50, help="crops of each config and variant (default 50)")
    p.add_argument("--threads", type=int, default=None, help="Cycles threads (default: all cores)")
    p.add_argument("--device", default="cpu", help="Cycles device (default cpu)")
    p.add_argument("--name", default="exposure", help="result file name under benchmarks/results/")
    args = p.parse_args(argv)

    from xsection_toolkit.blender_addon.renderer import BlenderRenderer
    from xsection_toolkit.pipelines.validate import MAX_CLIPPED_MEDIAN

    rows = []
    with BlenderRenderer(threads=args.threads, device=args.device) as renderer:
        for path in map(Path, args.configs):
            for variant, r in measure(path, args.crops, renderer).items():
                c, v = 100 * r["clipped"], r["value"]
                rows.append(f"| `{path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}` | {variant} | "
                            f"{len(c)} | **{np.median(c):.2f}** | {c.mean():.2f} | {np.percentile(c, 90):.2f} | "
                            f"{c.max():.1f} | {np.nanmedian(v):.0f} ({np.nanpercentile(v, 10):.0f}-"
                            f"{np.nanpercentile(v, 90):.0f}) | {len(c) / r['seconds'].sum():.2f} |")
                print(rows[-1], flush=True)
    lines = [f"Fraction of a crop's pixels at 255 in any channel, % (target: median <= {100 * MAX_CLIPPED_MEDIAN:g} %), "
             "and the target's brightness (mean sRGB value of its pixels, median and 10-90 % range over the crops).",
             "", "| config | lighting | crops | clipped median % | mean % | p90 % | max % | target brightness | crops/s |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |", *rows]
    write_result(args.name, "Exposure: clipped pixels per crop, before and after", lines)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
