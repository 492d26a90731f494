"""Multi-layer fusion on a cluttered tabletop orbit with concave objects: DF, first-layer GT thickness and L-layer
GT thickness (L = 2..4), per object and overall, under both occupancy rules.

    .venv/bin/python benchmarks/bench_fusion_layers.py                  # 24 frames, 320x240, about 128 voxels wide
    .venv/bin/python benchmarks/bench_fusion_layers.py --frames 8 --width 160 --height 120   # smoke run

The scene: the procedural bowl and mug (open, 4 mm walls: a side view's first layer is one wall) beside two
convex objects (master chef can, mustard bottle), 1-3 cm apart, so that they occlude each other over a 180 degree
orbit. Rendered with Blender (data passes, ``layers: 4``), fused object-only by
``xsection_toolkit.experiments.fusion_eval.evaluate_sequence``. Writes ``benchmarks/results/fusion_layers.md``
and the Figure-8-style curves ``benchmarks/results/fusion_layers_<rule>.png``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench_fusion import machine  # noqa: E402

from xsection_toolkit.dataset_spec.sequence import load_description  # noqa: E402
from xsection_toolkit.experiments.fusion_eval import evaluate_sequence, metrics_table, sequence_grid  # noqa: E402
from xsection_toolkit.pipelines.tabletop import TabletopConfig, render_sequence  # noqa: E402

OBJECTS = ("bowl", "mug", "master_chef_can", "mustard_bottle")
CONCAVE = ("bowl", "mug")
SLOTS = ((0.0, 0.0), (0.15, 0.0), (-0.03, 0.145), (0.06, -0.14))  # gaps 12-25 mm between footprints


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", default="out/bench-fusion-layers", help="sequence and report folder")
    p.add_argument("--frames", type=int, default=24)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--voxels", type=int, default=128, help="voxels along the grid's longest side")
    p.add_argument("--layers", type=int, default=4, help="layers rendered; fused with L = 2..this")
    p.add_argument("--results", default=str(ROOT / "benchmarks" / "results"), help="where the .md and .png go")
    args = p.parse_args(argv)
    out = Path(args.out)
    cfg = TabletopConfig(objects=OBJECTS, frames=args.frames, width=args.width, height=args.height,
                         render_rgb=False, arc_deg=180.0, layers=args.layers, slots=SLOTS)
    t0 = time.perf_counter()
    seq = render_sequence(cfg, out / "sequence", progress=False)
    t_render = time.perf_counter() - t0
    grid, _, _ = sequence_grid(load_description(seq), 0.01)
    voxel = float(max(grid.bounds_max - grid.bounds_min)) / args.voxels
    ks = tuple(range(2, args.layers + 1))
    results, timings = {}, {}
    for rule in ("paper", "inside"):
        t0 = time.perf_counter()
        results[rule] = evaluate_sequence(seq, out / f"report-{rule}", frames=args.frames, voxel_size=voxel,
                                          rule=rule, progress=False, layers=ks)
        timings[rule] = time.perf_counter() - t0
    results_dir = Path(args.results)
    results_dir.mkdir(parents=True, exist_ok=True)
    for rule in results:
        shutil.copyfile(out / f"report-{rule}" / "curves_layers.png", results_dir / f"fusion_layers_{rule}.png")

    cmd = "python benchmarks/bench_fusion_layers.py " + " ".join(argv if argv is not None else sys.argv[1:])
    m = machine()
    lines = [f"# Multi-layer fusion: {datetime.date.today().isoformat()}", "",
             f"`{cmd.strip()}` on {m['cpu']} ({m['nproc']} CPUs), python {m['python']}, numpy {m['numpy']}.", "",
             f"{args.frames} frames at {args.width}x{args.height}, objects {', '.join(OBJECTS)} at {SLOTS}; "
             f"grid {results['paper']['settings']['grid_shape']} at {voxel * 1000:.2f} mm, truncation 2 voxels; "
             f"render {t_render:.0f} s, fusion + evaluation {timings['paper']:.0f} s / {timings['inside']:.0f} s "
             f"(paper / inside rule). Interval rounding overlaps mended: "
             f"{results['paper']['interval_rounding_overlaps']}.", ""]
    for rule, r in results.items():
        lines += [f"## Occupancy rule '{rule}'", "", "All objects, mean over frames:", "", *metrics_table(r["table"]), "",
                  "All objects, after the last frame:", "", *metrics_table(r["final"]), ""]
        for n in OBJECTS:
            lines += [f"{n}, after the last frame:", "",
                      *metrics_table({meth: r["per_object"][meth][n] for meth in r["per_object"]}), ""]
        first = r["per_object"]["Ours (GT thickness)"]
        best = r["per_object"][f"L-layer GT thickness (L={ks[-1]})"]
        for n in CONCAVE:
            lines.append(f"- {n}: IoU first layer {first[n]['iou']:.3f} -> {ks[-1]} layers {best[n]['iou']:.3f} "
                         f"({best[n]['iou'] - first[n]['iou']:+.3f}); recall {first[n]['recall']:.3f} -> "
                         f"{best[n]['recall']:.3f}; precision {first[n]['precision']:.3f} -> {best[n]['precision']:.3f}")
        lines.append("")
    (results_dir / "fusion_layers.md").write_text("\n".join(lines))
    (out / "summary.json").write_text(json.dumps(results, indent=2, default=float))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
