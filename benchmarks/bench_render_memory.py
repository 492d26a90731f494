"""RSS of one warm session over many views: default-config scenes (objects, lights and materials change every
view) rendered as tiny regions around the object centre, RGB at 1 spp without denoising plus the data pass.

The region is cut small so that 1,000 views take minutes; everything that is built or re-parameterised per
view (pooled objects and lights, cached meshes and materials, Cycles' persistent scene) is exercised as in a
dataset run. ``--route pipeline`` renders whole samples through ``SyntheticDataset.render_item`` instead
(RGB 1 spp without denoising, so also the crop-grid RGB camera of ``render.rgb_grid: crop``, the composite and
the procedural rooms' window of each crop); ``--denoise`` adds the denoiser (on the CPU the in-process OIDN
device of ``blender_addon/oidn.py``). RSS is read from /proc every ``--every`` views.
"""

from __future__ import annotations

import argparse
import dataclasses
import resource
import sys
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402

from xsection_toolkit.blender_addon.renderer import BlenderRenderer  # noqa: E402
from xsection_toolkit.dataset_spec.config import load_config  # noqa: E402
from xsection_toolkit.pipelines.synthetic import SyntheticDataset  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def tiny(scene, size: int = 16):
    x0, y0, x1, y1 = scene.render.crop
    cx, cy = (x0 + x1) // 2, (y0 + y1) // 2
    w, h = scene.camera.width, scene.camera.height
    cx, cy = min(max(cx, size), w - size), min(max(cy, size), h - size)
    crop = (cx - size // 2, cy - size // 2, cx + size // 2, cy + size // 2)
    return dataclasses.replace(scene, render=dataclasses.replace(scene.render, crop=crop, samples=1, denoise=False))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--views", type=int, default=1000)
    ap.add_argument("--every", type=int, default=100)
    ap.add_argument("--route", choices=("views", "pipeline"), default="views",
                    help="views: tiny regions through the renderer; pipeline: whole samples through render_item")
    ap.add_argument("--denoise", action="store_true", help="pipeline route: denoise the 1-spp RGB")
    ap.add_argument("--cycles-denoiser", action="store_true", help="with --denoise: Cycles denoises, not this process")
    ap.add_argument("--name", default="render_memory", help="result file name under benchmarks/results/")
    args = ap.parse_args()
    pipeline = args.route == "pipeline"
    overrides = {"render": {"samples": 1, "denoise": args.denoise}} if pipeline else None
    ds = SyntheticDataset(load_config(ROOT / "configs/default.yaml", overrides))
    renderer = BlenderRenderer(in_process_denoise=not args.cycles_denoiser)
    marks = []
    t0 = time.perf_counter()
    for i in range(args.views):
        if pipeline:
            ds.render_item(renderer, i % ds.num_samples, defaultdict(float))
        else:
            renderer.render(tiny(ds.scene(ds.plan(i % ds.num_samples))))
        if (i + 1) % args.every == 0:
            marks.append((i + 1, rss_mib()))
            print(f"view {i + 1}: RSS {marks[-1][1]:.0f} MiB", flush=True)
    per_view = 1000 * (time.perf_counter() - t0) / args.views
    renderer.close()
    first = marks[0][1]
    denoiser = ("in-process OIDN" if renderer.denoises_in_process() else "Cycles' OIDN") if args.denoise else "no denoiser"
    what = (f"whole samples through render_item (RGB 1 spp, {denoiser}, crop regions, rgb_grid "
            f"{ds.config['render']['rgb_grid']})" if pipeline else "16x16 px regions, RGB 1 spp + data pass")
    rows = [f"{args.views} views of the default config's scenes (samples cycled over all {ds.num_samples}, all "
            f"{len(ds.objects)} objects), {what}, {per_view:.0f} ms/view.", "",
            "| views | RSS (MiB) | vs first mark |", "|---|---|---|"]
    rows += [f"| {n} | {r:.0f} | {r - first:+.0f} |" for n, r in marks]
    rows += ["", f"Growth from view {marks[0][0]} to view {marks[-1][0]}: {marks[-1][1] - first:+.0f} MiB; "
                 f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB."]
    write_result(args.name, "Render session memory over many views", rows)


if __name__ == "__main__":
    main()
