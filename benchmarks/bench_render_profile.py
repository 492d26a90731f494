"""Where a default-config view spends its time: scene build, Cycles sync, path tracing, denoising, readback.

Views are the default config's (configs/default.yaml: 640x480, crop region, 16 spp + OIDN) first samples,
rendered through ``BlenderRenderer.render``. Per render pass the stages are timed from the renderer's own
stats and from ``bpy.app.handlers``:

- **build**: ``stats["build_s"]`` (objects, lights, world and camera of the view);
- **sync**: from the render call to Cycles' first "Rendering" status line (``render_stats`` handler), i.e.
  depsgraph evaluation, scene export to Cycles, shader compilation and BVH build;
- **path tracing** and **denoising**: from that line to ``render_post``; the split is the difference between
  the same views with and without OIDN (denoising is only the extra time it adds);
- **readback**: ``render_post`` to the arrays (file write and read, decoding).

Every sample count is rendered on the same views, interleaved view by view, so the load of other processes
falls on all of them alike. ``--grid crop`` renders each view's RGB pass as the default config does
(``render.rgb_grid: crop``): on the crop's own pixels where the crop box is larger than the crop.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bpy  # noqa: E402
from common import write_result  # noqa: E402

from xsection_toolkit.blender_addon.renderer import BlenderRenderer  # noqa: E402
from xsection_toolkit.dataset_spec import crop  # noqa: E402
from xsection_toolkit.dataset_spec.config import load_config  # noqa: E402
from xsection_toolkit.pipelines.sample import crop_grid_scene  # noqa: E402
from xsection_toolkit.pipelines.synthetic import SyntheticDataset  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


class StageClock:
    """Timestamps of Cycles' render events during one ``bpy.ops.render.render`` call."""

    def __init__(self):
        self.marks: dict[str, float] = {}
        bpy.app.handlers.render_pre.append(self._pre)
        bpy.app.handlers.render_stats.append(self._stats)
        bpy.app.handlers.render_post.append(self._post)

    def reset(self):
        self.marks = {}

    def _pre(self, *_):
        self.marks.setdefault("pre", time.perf_counter())

    def _stats(self, text, *_):
        # "Rendering" (or "Sample") status lines start once sync is done; "Denoising" once sampling is done.
        t = time.perf_counter()
        if ("Sample" in text or "Rendering" in text) and "sampling" not in self.marks:
            self.marks["sampling"] = t
        if "Denoising" in text and "denoise" not in self.marks:
            self.marks["denoise"] = t

    def _post(self, *_):
        self.marks["post"] = time.perf_counter()


def profile_view(renderer, clock, scene, passes):
    """{stage: seconds} of one pass of one view."""
    stages = {}
    t0 = time.perf_counter()
    original = renderer._render_pass

    def timed_pass(kind, *a, **k):
        clock.reset()
        t = time.perf_counter()
        out = original(kind, *a, **k)
        end = time.perf_counter()
        m = clock.marks
        pre, post = m.get("pre", t), m.get("post", end)
        sampling = m.get("sampling", pre)
        stages[f"{kind}_call_to_pre"] = pre - t
        stages[f"{kind}_sync"] = sampling - t
        stages[f"{kind}_trace_denoise"] = post - sampling
        stages[f"{kind}_denoise_marked"] = post - m["denoise"] if "denoise" in m else 0.0
        stages[f"{kind}_readback"] = end - post
        stages[f"{kind}_pass"] = end - t
        return out

    renderer._render_pass = timed_pass
    try:
        result = renderer.render(scene, passes)
    finally:
        renderer._render_pass = original
    stages["build"] = result.stats["build_s"]
    stages["total"] = time.perf_counter() - t0
    return stages


def on_crop_grid(ds, renderer, scene):
    """``scene`` with its RGB pass on the crop grid where the pipeline puts it (the box from a data render)."""
    res = renderer.render(scene, tuple(k for k in scene.render.passes if k != "rgb"))
    box = crop.crop_box_4x3(res.full_frame()["instance"] == 1, ds.config["crop"]["margin"])
    if box[2] - box[0] <= ds.crop_size[0]:
        return scene
    return crop_grid_scene(ds, scene, res.crop, box)[0]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--samples", type=int, nargs="+", default=[1, 4, 16, 64])
    ap.add_argument("--grid", choices=("frame", "crop"), default="frame",
                    help="RGB pass on the frame's pixels (a60285b's way) or as render.rgb_grid: crop puts it")
    ap.add_argument("--name", default="render_profile", help="result file name under benchmarks/results/")
    args = ap.parse_args()
    base = load_config(ROOT / "configs/default.yaml")
    ds = SyntheticDataset(base)
    # (samples, denoise) variants, each rendered on every view in turn.
    variants = [(n, d) for n in args.samples for d in (False, True)]
    renderer = BlenderRenderer()
    clock = StageClock()
    scenes = [ds.scene(ds.plan(i)) for i in range(args.views)]
    if args.grid == "crop":
        scenes = [on_crop_grid(ds, renderer, sc) for sc in scenes]
    rgb_px = [(c[2] - c[0]) * (c[3] - c[1]) for c in (s.render.rgb_crop or s.render.crop for s in scenes)]
    # Warm: meshes and kernels loaded, so the first variant does not pay the session's start.
    renderer.render(scenes[0])
    times: dict[tuple, list[dict]] = {v: [] for v in variants}
    for sc in scenes:
        for v in variants:
            n, d = v
            sc.render.samples, sc.render.denoise = n, d
            times[v].append(profile_view(renderer, clock, sc, None))
    renderer.close()

    def med(v, key):
        return 1000 * statistics.median(t[key] for t in times[v])

    rows = [f"{args.views} views of the default config (samples 0..{args.views - 1}, RGB on the {args.grid} grid: "
            f"{statistics.median(rgb_px):.0f} px median RGB area, {sum(s.render.rgb_camera is not None for s in scenes)} "
            "on a crop grid), each variant rendered on every view in turn; medians in ms per view.", "",
            "| spp | OIDN | build | RGB sync | RGB trace (+denoise) | RGB readback | data pass | total |",
            "|---|---|---|---|---|---|---|---|"]
    for v in variants:
        n, d = v
        rows.append(f"| {n} | {'on' if d else 'off'} | {med(v, 'build'):.0f} | {med(v, 'rgb_sync'):.0f} | "
                    f"{med(v, 'rgb_trace_denoise'):.0f} | {med(v, 'rgb_readback'):.0f} | {med(v, 'data_pass'):.0f} | "
                    f"{med(v, 'total'):.0f} |")
    rows += ["", "Denoising cost (OIDN on minus off, same views, median of per-view differences):", ""]
    for n in args.samples:
        diffs = [a["total"] - b["total"] for a, b in zip(times[(n, True)], times[(n, False)])]
        rows.append(f"- {n} spp: {1000 * statistics.median(diffs):+.0f} ms")
    rows += ["", "Per-sample cost (least squares of RGB trace time without OIDN on spp):", ""]
    xs = args.samples
    ys = [med((n, False), "rgb_trace_denoise") for n in xs]
    mx, my = statistics.fmean(xs), statistics.fmean(ys)
    slope = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)
    rows.append(f"- {slope:.1f} ms per sample, {my - slope * mx:.0f} ms at 0 samples")
    write_result(args.name, "Render profile (default config, one view)", rows)


if __name__ == "__main__":
    main()
