"""Fusion speed: ms per frame and voxel updates per second, DF and thickness fusion, on the fuser's engine (the
compiled numba kernel, all worker threads and one), against Open3D's ``UniformTSDFVolume`` (depth only, CPU) on
the same frames.

    .venv/bin/python benchmarks/bench_fusion.py                 # 128^3 and 256^3, both scenes
    .venv/bin/python benchmarks/bench_fusion.py --quick         # fewer frames and one round, for a smoke run

Scenes (analytic depth and thickness from ``xsection_toolkit.fusion.synthetic``, 640x480, truncation 4 voxels):

- ``tabletop``: the YCB-Video ground-truth grid (x, y in [-0.75, 0.75] m, z in [-0.3, 1.2] m), a table plane
  with six objects, YCB-Video intrinsics (fx 1066.8), an orbit at 0.9 m: a realistic, narrow frustum;
- ``fullview``: the same grid and objects seen from 2.4 m with NYU intrinsics (fx 518.9): the frustum covers
  nearly the whole grid, the worst case for frustum culling.

Every (scene, grid, method) runs in its own process (so one library's idle OpenMP workers never spin on
another's time), over all frames, one volume per run; the first frame is a warm-up and is not timed. Rounds
repeat the whole set in alternating order, so slow drifts of background load on a shared machine hit all methods
alike. The table gives the median, minimum and 90th percentile of the per-frame wall times pooled over rounds.

"Voxel updates" are voxels whose weight grew. Open3D reports none, so its update rate uses this toolkit's DF
count on the same frames (the two update the same voxels to within 0.5 %, see tests/test_fusion.py); Open3D's
"grid voxels/s" is resolution^3 / time (it visits every voxel). Open3D is a benchmark-only dependency.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shlex
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from xsection_toolkit.dataset_spec.camera import NYU_K, YCBV_K_0000_0059  # noqa: E402
from xsection_toolkit.dataset_spec.files import write_text_atomic  # noqa: E402
from xsection_toolkit.fusion import OutOfBoundsWarning, TSDFVolume  # noqa: E402
from xsection_toolkit.fusion import synthetic as syn  # noqa: E402
from xsection_toolkit.fusion.groundtruth import YCBV_BOUNDS_MAX, YCBV_BOUNDS_MIN  # noqa: E402

W, H = 640, 480


def objects():
    def box(he, x, y, yaw):
        T = np.eye(4)
        c, s = np.cos(yaw), np.sin(yaw)
        T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        T[:3, 3] = (x, y, he[2])
        return syn.Box(he, T)

    spheres = [syn.Sphere((0.0, 0.0, 0.06), 0.06), syn.Sphere((0.18, 0.12, 0.04), 0.04),
               syn.Sphere((-0.15, 0.2, 0.08), 0.08)]
    boxes = [box((0.08, 0.03, 0.11), -0.2, -0.1, 0.3), box((0.045, 0.045, 0.05), 0.15, -0.18, 1.0),
             box((0.1, 0.06, 0.025), 0.05, 0.28, -0.4)]
    return spheres, boxes, [syn.Plane((0, 0, 0), (0, 0, 1))]


def scene_frames(name, n):
    spheres, boxes, planes = objects()
    if name == "tabletop":
        K = np.array(YCBV_K_0000_0059)
        poses = syn.orbit_poses((0, 0, 0.05), 0.9, n, elevation_deg=40)
    elif name == "fullview":
        K = np.array(NYU_K)
        poses = syn.orbit_poses((0, 0, 0.45), 2.4, n, elevation_deg=30)
    else:
        raise ValueError(f"scene: unknown {name!r}")
    return K, [syn.render(K, W, H, T, spheres, boxes, planes) for T in poses]


def grid_params(res):
    origin = np.array(YCBV_BOUNDS_MIN)
    length = YCBV_BOUNDS_MAX[0] - YCBV_BOUNDS_MIN[0]
    return origin, length, 4 * length / res


# --- one measurement, in its own process --------------------------------------------------------------------------


def make_runner(method, res):
    """``method``: "open3d" or "numba:<threads>:<df|thick>" (the fuser's one engine)."""
    origin, length, tau = grid_params(res)
    if method == "open3d":
        import open3d as o3d

        vol = o3d.pipelines.integration.UniformTSDFVolume(
            length, res, tau, o3d.pipelines.integration.TSDFVolumeColorType.NoColor,
            np.asarray(origin, float).reshape(3, 1))
        blank = o3d.geometry.Image(np.zeros((H, W, 3), np.uint8))

        def run(fr, K):
            intr = o3d.camera.PinholeCameraIntrinsic(W, H, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
            rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
                blank, o3d.geometry.Image(fr.depth), depth_scale=1.0, depth_trunc=1e3, convert_rgb_to_intensity=False)
            t = time.perf_counter()
            vol.integrate(rgbd, intr, np.linalg.inv(fr.world_from_camera))
            return time.perf_counter() - t, None

        return run
    engine, threads, kind = method.split(":")
    if engine != "numba":
        raise ValueError(f"method: unknown engine {engine!r} (the fuser has one, numba)")
    vol = TSDFVolume(origin, origin + length, length / res, tau, threads=int(threads))

    def run(fr, K):
        t = time.perf_counter()
        st = vol.integrate(fr.depth, K, fr.world_from_camera, thickness_m=fr.thickness if kind == "thick" else None)
        return time.perf_counter() - t, st.voxels_updated

    return run


def worker(scene, res, method, n):
    warnings.simplefilter("ignore", OutOfBoundsWarning)  # the table plane runs past the grid on purpose
    K, frames = scene_frames(scene, n)
    run = make_runner(method, res)
    out = [run(fr, K) for fr in frames][1:]  # frame 0 warms caches, allocators and thread pools
    print(json.dumps(out))


# --- orchestration ------------------------------------------------------------------------------------------------


def machine():
    model = "unknown"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"nproc": os.cpu_count(), "cpu": model, "python": platform.python_version(), "numpy": np.__version__}


def methods_for(with_o3d):
    n = len(os.sched_getaffinity(0))
    out = [("Open3D UniformTSDFVolume, DF", "open3d")] if with_o3d else []
    variants = [(f"numba {n} threads (default)", n)] + ([("numba 1 thread", 1)] if n > 1 else [])
    for label, t in variants:
        for kind, name in (("df", "DF"), ("thick", "thickness")):
            out.append((f"xsection {label}, {name}", f"numba:{t}:{kind}"))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--res", type=int, nargs="+", default=[128, 256])
    ap.add_argument("--frames", type=int, default=13, help="frames per scene (the first is a warm-up)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--scenes", nargs="+", default=["tabletop", "fullview"])
    ap.add_argument("--no-open3d", action="store_true")
    ap.add_argument("--quick", action="store_true", help="5 frames, 1 round")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "fusion.md"))
    ap.add_argument("--worker", nargs=4, metavar=("SCENE", "RES", "METHOD", "FRAMES"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        scene, res, method, n = args.worker
        return worker(scene, int(res), method, int(n))
    n = 5 if args.quick else args.frames
    rounds = 1 if args.quick else args.rounds
    versions = []
    with_o3d = not args.no_open3d
    if with_o3d:
        try:
            import open3d

            versions.append(f"Open3D {open3d.__version__}")
        except Exception as e:  # noqa: BLE001 - ImportError or OSError (libusb)
            print(f"open3d unavailable ({type(e).__name__}: {e}); no Open3D rows", file=sys.stderr)
            with_o3d = False
    import numba

    versions.append(f"numba {numba.__version__}")
    methods = methods_for(with_o3d)
    samples = {}
    load0 = os.getloadavg()
    t_start = time.time()
    for rnd in range(rounds):
        for scene in args.scenes:
            for res in args.res:
                order = methods if rnd % 2 == 0 else methods[::-1]
                for label, key in order:
                    print(f"round {rnd + 1}/{rounds}: {scene} {res}^3 {label}", file=sys.stderr, flush=True)
                    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", scene, str(res), key, str(n)]
                    res_ = subprocess.run(cmd, capture_output=True, text=True, check=True)
                    samples.setdefault((scene, res, label), []).extend(json.loads(res_.stdout.strip().splitlines()[-1]))
    load1 = os.getloadavg()
    rows = []
    for scene in args.scenes:
        for res in args.res:
            df_updates = next((np.array([u for _, u in samples[(scene, res, lb)]]) for lb, k in methods
                               if k.endswith(":df")), None)
            for label, key in methods:
                s = samples[(scene, res, label)]
                t = np.array([x for x, _ in s])
                u = np.array([x for _, x in s]) if key != "open3d" else df_updates
                rows.append(dict(
                    scene=scene, res=res, method=label, ms=float(np.median(t)) * 1e3, best=float(t.min()) * 1e3,
                    p90=float(np.quantile(t, 0.9)) * 1e3,
                    updates=float(np.median(u)) if u is not None else float("nan"),
                    rate=float(np.median(u / t)) if u is not None else float("nan"),
                    grid_rate=res**3 / float(np.median(t)) if key == "open3d" else None))
    mi = machine()
    cmd = " ".join(shlex.quote(a) for a in [".venv/bin/python", "benchmarks/bench_fusion.py", *(argv or sys.argv[1:])])
    out = [
        "# Fusion benchmark",
        "",
        f"- Date: {datetime.datetime.now().astimezone().isoformat(timespec='seconds')} "
        f"({(time.time() - t_start) / 60:.1f} min)",
        f"- Machine: {mi['nproc']} CPUs ({mi['cpu']}), Python {mi['python']}, NumPy {mi['numpy']}, "
        + ", ".join(versions),
        f"- Load average (1 min) at start / end: {load0[0]:.2f} / {load1[0]:.2f}. A shared machine: other jobs ran "
        "alongside, so the minimum is the closest to an idle machine and the median to a busy one.",
        f"- Command: `{cmd}`",
        f"- {n - 1} timed 640x480 frames per run after one warm-up, {rounds} round(s), each (scene, grid, method) in "
        "its own process; wall time per `integrate` call. Grid: the YCB-Video GT box (1.5 m cube), truncation 4 "
        "voxels.",
        "",
        "| scene | grid | method | ms / frame (median) | min | p90 | voxel updates / frame | M voxel updates / s "
        "| M grid voxels / s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        gr = f"{r['grid_rate'] / 1e6:.0f}" if r["grid_rate"] else ""
        out.append(f"| {r['scene']} | {r['res']}^3 | {r['method']} | {r['ms']:.1f} | {r['best']:.1f} | {r['p90']:.1f} "
                   f"| {r['updates'] / 1e6:.2f} M | {r['rate'] / 1e6:.0f} | {gr} |")
    out.append("")
    out.append("Target: thickness fusion no slower than Open3D's depth-only integration. Verdicts for the default "
               "configuration (numba, one worker thread per CPU; Open3D also uses every CPU), and for one thread:")
    out.append("")
    verdict = lambda a, b: "met" if a <= b else "missed"  # noqa: E731
    for scene in args.scenes:
        for res in args.res:
            rs = [r for r in rows if r["scene"] == scene and r["res"] == res]
            o3 = next((r for r in rs if r["method"].startswith("Open3D")), None)
            for tag in ("(default)", "1 thread"):
                ours = next((r for r in rs if "numba" in r["method"] and tag in r["method"]
                             and r["method"].endswith("thickness")), None)
                if o3 and ours:
                    out.append(
                        f"- {scene} {res}^3, {ours['method']}: median {ours['ms']:.1f} ms vs Open3D {o3['ms']:.1f} ms: "
                        f"{verdict(ours['ms'], o3['ms'])} (x{o3['ms'] / ours['ms']:.2f}); best case "
                        f"{ours['best']:.1f} ms vs {o3['best']:.1f} ms: {verdict(ours['best'], o3['best'])} "
                        f"(x{o3['best'] / ours['best']:.2f}).")
    out += [
        "",
        "Notes:",
        "",
        "- xsection skips the voxels a frame cannot touch: each 8^3 block is classified from its corners against the "
        "frustum's side planes and min/max pyramids of the per-pixel update limits; blocks wholly in front of every "
        "surface band (or inside a thickness interior) are updated without projecting a voxel, and only blocks near "
        "surfaces, silhouettes and the frustum's edges run the per-voxel rule. Open3D visits every voxel of the grid. "
        "xsection's cost therefore grows with the voxels a frame reaches (compare the two scenes), Open3D's with the "
        "grid.",
        "- numba (the fuser's one engine, `device=\"auto\"` on every machine) compiles that classification and the "
        "per-voxel rule; a frame's fixed cost (input checks, the pixel pyramid of a 640x480 frame) is about 1 ms. "
        "There is no GPU engine (none measured here).",
    ]
    text = "\n".join(out) + "\n"
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, text)
    print(text)


if __name__ == "__main__":
    main()
