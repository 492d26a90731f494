"""Drift of the pose estimation of ``xsection reconstruct`` (``fusion/odometry.py``: Open3D RGB-D odometry, hybrid
Jacobian, frame to keyframe) on the textured NumPy tabletop of ``tests/odometry_fixture.py``: an orbit at 0.55 m,
35 degrees up, exact depth or Kinect v1 noise (``pipelines/sensors.py``), against frame-to-frame registration.

    python benchmarks/bench_odometry.py --frames 90 --step-deg 2 --width 320
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))
from common import write_result  # noqa: E402
from odometry_fixture import tabletop  # noqa: E402

from xsection_toolkit.fusion.odometry import estimate_poses, trajectory_errors  # noqa: E402
from xsection_toolkit.pipelines import sensors  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=90)
    ap.add_argument("--step-deg", type=float, default=2.0, help="orbit angle between frames")
    ap.add_argument("--width", type=int, default=320, help="image width (4:3)")
    args = ap.parse_args()
    rgbs, depths, _, truth, K = tabletop(args.frames, args.step_deg, args.width)
    rng = np.random.default_rng(0)
    noisy = [sensors.apply(d, rng, K, {"model": "kinect_v1"}) for d in depths]
    rows = ["| depth | registration | tracked | keyframes | path m | last-frame translation error | last-frame "
            "rotation error | ATE RMSE | RPE per frame | ms/frame |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for depth_name, ds in (("exact", depths), ("Kinect v1 noise", noisy)):
        for reg, kd in (("frame to keyframe (10 deg / 10 cm)", 10.0), ("frame to frame", 0.0)):
            t = time.perf_counter()
            r = estimate_poses(zip(rgbs, ds, [K] * len(ds)), anchor=truth[0], keyframe_deg=kd,
                               keyframe_m=0.10 if kd else 0.0, total=len(ds), progress=False)
            ms = 1000 * (time.perf_counter() - t) / len(ds)
            ok = [i for i, p in enumerate(r.poses) if p is not None]
            e = trajectory_errors([r.poses[i] for i in ok], [truth[i] for i in ok])
            rows.append(f"| {depth_name} | {reg} | {r.tracked}/{len(ds)} | {len(r.keyframes)} | "
                        f"{e['path_length_m']:.2f} | {100 * e['final_translation_error_m']:.2f} cm "
                        f"({100 * e['final_translation_error_m'] / e['path_length_m']:.2f} % of path) | "
                        f"{e['final_rotation_error_deg']:.2f} deg | {1000 * e['ate_rmse_m']:.1f} mm | "
                        f"{1000 * e['rpe_translation_m']:.2f} mm, {e['rpe_rotation_deg']:.3f} deg | {ms:.0f} |")
    rows += ["", f"{args.frames} frames, {args.width}x{args.width * 3 // 4}, {args.step_deg} deg apart "
             f"({args.frames * args.step_deg:.0f} deg of orbit); the estimate is anchored at the first true pose; "
             "ATE after the best rigid alignment (Horn), as the TUM benchmark computes it."]
    write_result("odometry", "Pose estimation drift (Open3D RGB-D odometry)", rows)


if __name__ == "__main__":
    main()
