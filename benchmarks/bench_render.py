"""Render-core speed and memory: ms per view for the data pass and for RGB at 16 and 64 spp, on the full
640x480 frame and on a 160x120 crop region of it; RSS over 200 views in one session.

Scene: three embedded objects on a table-like box, three point lights, the YCB-Video camera.
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402

from xsection_toolkit.blender_addon.renderer import BlenderRenderer  # noqa: E402
from xsection_toolkit.dataset_spec.camera import YCBV_K_0000_0059, PinholeCamera, look_at  # noqa: E402
from xsection_toolkit.dataset_spec.scene import LightSpec, ObjectSpec, RenderSettings, Scene  # noqa: E402
from xsection_toolkit.pipelines.objects import embedded_objects  # noqa: E402


def make_scene(objects, samples: int, crop=None, passes=("rgb", "depth", "instance", "thickness"), angle=0.0) -> Scene:
    slots = [(-0.12, 0.0), (0.0, 0.05), (0.12, -0.02)]
    specs = []
    for (x, y), model in zip(slots, objects):
        T = np.eye(4)
        c, s = np.cos(angle), np.sin(angle)
        T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        T[:3, 3] = (x, y, (model.extent_m[2] if model.extent_m else 0.1) / 2)
        specs.append(ObjectSpec(model.mesh_path, T, model.name, model.texture_path))
    cam = look_at([0.0, -0.75, 0.45], [0.0, 0.0, 0.05])
    lights = [LightSpec(np.array(p), "point", (1, 1, 1), 60.0, 0.1) for p in ([0.5, -0.5, 1.0], [-0.6, -0.3, 0.8], [0, 0.6, 1.2])]
    return Scene(PinholeCamera(np.array(YCBV_K_0000_0059), 640, 480), cam, specs, lights,
                 RenderSettings(samples=samples, seed=0, denoise=True, crop=crop, passes=passes))


def timed(renderer, scene, passes, repeats):
    renderer.render(scene, passes)  # warm: meshes cached, kernels loaded
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        renderer.render(scene, passes)
        out.append(1000 * (time.perf_counter() - t))
    return statistics.median(out)


def rss_mib() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--views", type=int, default=200)
    args = ap.parse_args()
    objects = embedded_objects()[:3]
    renderer = BlenderRenderer()
    crop = (240, 180, 400, 300)
    rows = ["| pass | full 640x480 (ms/view) | 160x120 crop region (ms/view) | speed-up |", "|---|---|---|---|"]
    for label, passes, samples in (("data (depth, instance, thickness), 1 spp", ("depth", "instance", "thickness"), 1),
                                   ("RGB 16 spp + denoise", ("rgb",), 16), ("RGB 64 spp + denoise", ("rgb",), 64)):
        full = timed(renderer, make_scene(objects, samples), passes, args.repeats)
        part = timed(renderer, make_scene(objects, samples, crop), passes, args.repeats)
        rows.append(f"| {label} | {full:.0f} | {part:.0f} | {full / part:.1f}x |")
        print(rows[-1], flush=True)
    rss = []
    t0 = time.perf_counter()
    for i in range(args.views):
        renderer.render(make_scene(objects, 4, crop, angle=0.03 * i))
        rss.append(rss_mib())
    per_view = 1000 * (time.perf_counter() - t0) / args.views
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    first, last = np.mean(rss[:20]), np.mean(rss[-20:])
    rows += ["", f"Memory over {args.views} views in one session (crop region, RGB 4 spp + data pass, "
                 f"{per_view:.0f} ms/view): RSS {rss[0]:.0f} MiB after the first view, mean of the first 20 views "
                 f"{first:.0f} MiB, of the last 20 {last:.0f} MiB (growth {last - first:+.0f} MiB); "
                 f"peak RSS of the process {peak:.0f} MiB."]
    write_result("render", "Render core (Cycles CPU)", rows)


if __name__ == "__main__":
    main()
