"""Synthetic pipeline throughput: crops/s of configs/default.yaml with crop-region rendering against rendering
the full frame and cropping afterwards (same outputs), and the share of time in each stage."""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402

from xsection_toolkit.dataset_spec.config import load_config  # noqa: E402
from xsection_toolkit.dataset_spec.crop import CROP_SIZE  # noqa: E402
from xsection_toolkit.pipelines import synthetic  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def measure(region: str, views: int) -> dict:
    config = load_config(ROOT / "configs" / "default.yaml",
                         {"views_per_object": views, "samples_per_shard": 1000, "render": {"region": region}})
    with tempfile.TemporaryDirectory() as tmp:
        return synthetic.run(config, Path(tmp) / "ds", progress=False)


def shares(report: dict) -> str:
    t = {k: v for k, v in report["stats"].items() if k not in ("samples", "items", "skipped_shards")}
    busy = sum(t.values())
    return ", ".join(f"{k} {100 * v / busy:.0f}%" for k, v in sorted(t.items(), key=lambda kv: -kv[1]))


def interleaved(views: int) -> dict:
    """Seconds per crop of each route, the same samples taken by every route in turn, in one session: the crop
    region (the default), the crop region with Cycles' denoiser instead of the in-process one, and the full frame
    (over the in-process size limit, so Cycles denoises it either way).

    Each route has its own dataset object, as a run of its own would; the default's procedural rooms are made over
    each crop's window (``ProceduralBackgrounds.get(i, window)``), the same for every route."""
    import time
    from collections import defaultdict

    from xsection_toolkit.blender_addon.renderer import BlenderRenderer

    routes = {"crop": ("crop", True), "crop_cycles": ("crop", False), "full": ("full", True)}
    sets = {name: synthetic.SyntheticDataset(load_config(ROOT / "configs" / "default.yaml",
                                                         {"render": {"region": region}}))
            for name, (region, _) in routes.items()}
    order = list(routes)
    seconds: dict = defaultdict(list)
    with BlenderRenderer() as renderer:
        # Warm (kernels, denoiser) on a dataset object of its own, so no route's caches are filled.
        synthetic.render_sample(synthetic.SyntheticDataset(load_config(ROOT / "configs" / "default.yaml")), renderer, 0)
        for i in range(views):
            for name in (order if i % 2 == 0 else order[::-1]):
                ds, stats = sets[name], defaultdict(float)
                renderer.in_process_denoise = routes[name][1]
                t = time.perf_counter()
                ds.render_item(renderer, i, stats)  # what the shard engine calls, background prefetch included
                ds.feed.wait()  # started by this item: its cost, not the other route's
                seconds[name].append(time.perf_counter() - t)
                seconds[name + "_render"].append(stats["render_rgb"] + stats["render_data"] + stats["render_build"])
    return seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--views", type=int, default=3, help="views per object for the crop-region run (11 objects)")
    ap.add_argument("--full-views", type=int, default=1, help="views per object for the full-frame run")
    ap.add_argument("--interleaved", type=int, default=0, metavar="N",
                    help="instead: samples 0..N-1 rendered by every route in turn in one warm session "
                         "(110: the whole default dataset)")
    ap.add_argument("--name", default=None, help="result file name under benchmarks/results/ (--interleaved)")
    args = ap.parse_args()
    if args.interleaved:
        sec = interleaved(args.interleaved)
        rate = {k: len(v) / sum(v) for k, v in sec.items() if not k.endswith("_render")}
        render_ms = {k: 1000 * sum(sec[k + "_render"]) / len(sec[k]) for k in rate}
        names = {"crop": "crop region (default: in-process denoiser)", "crop_cycles": "crop region, Cycles' denoiser",
                 "full": "full frame, then crop (Cycles' denoiser: a frame is over the in-process size limit)"}
        rows = ["| rendering | crops | crops/s (warm session, plan to crop) | render calls, ms per crop |",
                "|---|---|---|---|"]
        rows += [f"| {names[k]} | {len(sec[k])} | {rate[k]:.2f} | {render_ms[k]:.0f} |" for k in names]
        rows += ["", f"Crop-region rendering: **{rate['crop'] / rate['full']:.1f}x** the throughput of the full-frame "
                     f"way ({render_ms['full'] / render_ms['crop']:.1f}x in the render calls alone); with Cycles' "
                     f"denoiser on the crops too, {rate['crop_cycles'] / rate['full']:.1f}x. Samples "
                     f"0-{args.interleaved - 1} are rendered by every route in turn (order reversed every other "
                     "sample) in one session through `render_item`."]
        write_result(args.name or "dataset_interleaved",
                     "Synthetic pipeline: crop region against full frame, interleaved", rows)
        return
    crop = measure("crop", args.views)
    full = measure("full", args.full_views)
    rows = ["| rendering | crops | wall (s) | crops/s | time per stage |", "|---|---|---|---|---|",
            f"| crop region (default) | {crop['samples_rendered']} | {crop['wall_s']:.1f} | {crop['crops_per_s']:.2f} | {shares(crop)} |",
            f"| full frame, then crop | {full['samples_rendered']} | {full['wall_s']:.1f} | {full['crops_per_s']:.2f} | {shares(full)} |",
            "", f"Crop-region rendering: **{crop['crops_per_s'] / full['crops_per_s']:.1f}x** the throughput of the "
                f"full-frame way (640x480, NYU intrinsics, 16 spp RGB + OIDN denoise, 1-spp data pass, {CROP_SIZE[0]}x{CROP_SIZE[1]} crops; "
                f"wall time includes Blender start-up and writing shards)."]
    write_result("dataset", "Synthetic pipeline (configs/default.yaml)", rows)


if __name__ == "__main__":
    main()
