"""Depth-sensor models (``pipelines/sensors.py``): measured against published axial std over a flat wall at 1 m
and 2 m (640x480, NYU intrinsics, default parameters, seed 0), Kinect v1's disparity step and projector
shadow, and ms per 640x480 frame. Prints a Markdown table; writes nothing."""

from __future__ import annotations

import time

import numpy as np

from xsection_toolkit.dataset_spec.camera import NYU_K
from xsection_toolkit.pipelines import sensors

K = np.array(NYU_K)
FX = K[0, 0]
H, W = 480, 640
FORMULA = {
    "gaussian": ("0.002 z^2", lambda z: 0.002 * z ** 2),
    "kinect_v1": ("0.0012 + 0.0019 (z - 0.4)^2", lambda z: 0.0012 + 0.0019 * (z - 0.4) ** 2),
    "d435": ("z^2 0.08 / (f 0.05)", lambda z: z ** 2 * 0.08 / (FX * 0.05)),
    "azure_kinect": ("0.001 + 0.001 z", lambda z: 0.001 + 0.001 * z),
}


def main() -> None:
    print("| model | formula | std at 1 m: measured / formula (mm) | std at 2 m: measured / formula (mm) | ms per frame |")
    print("| --- | --- | --- | --- | --- |")
    for model, (text, sigma) in FORMULA.items():
        cells = []
        for z in (1.0, 2.0):
            out = sensors.apply(np.full((H, W), z, np.float32), np.random.default_rng(0), K, {"model": model})
            cells.append(f"{out[out > 0].std() * 1e3:.2f} / {sigma(z) * 1e3:.2f}")
        scene = np.full((H, W), 2.0, np.float32)
        scene[160:320, 280:400] = 1.0
        t = time.perf_counter()
        for seed in range(5):
            sensors.apply(scene, np.random.default_rng(seed), K, {"model": model})
        ms = (time.perf_counter() - t) / 5 * 1e3
        print(f"| {model} | {text} | {cells[0]} | {cells[1]} | {ms:.0f} |")
    ramp = np.repeat(np.linspace(1.0, 1.03, H, dtype=np.float32)[:, None], W, axis=1)
    out = sensors.apply(ramp, np.random.default_rng(0), K, {"model": "kinect_v1", "lateral_px": 0.0})
    levels = np.unique(out[out > 0].astype(np.float64))
    step = np.diff(levels[(levels > 1.0) & (levels < 1.03)]).mean()
    print(f"\nkinect_v1 disparity levels near 1 m: {step * 1e3:.2f} mm apart "
          f"(predicted z^2 / (8 f b) = {1 / (8 * 580 * 0.075) * 1e3:.2f} mm)")
    out = sensors.apply(scene, np.random.default_rng(0), K, {"model": "kinect_v1", "lateral_px": 0.0,
                                                             "edge_dropout": 0.0})
    band = int((out[200:280, :280] == 0).sum(axis=1).mean())
    print(f"kinect_v1 projector shadow left of a 1 m box on a 2 m wall: {band} px "
          f"(predicted f b (1/z_near - 1/z_far) = {FX * 0.075 * 0.5:.1f} px); right of it: "
          f"{int((out[200:280, 400:] == 0).sum())} px")


if __name__ == "__main__":
    main()
