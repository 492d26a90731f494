"""Image quality and speed of RGB render settings against a 512-sample reference, on default-config crops.

The test set is the first ``--crops`` samples of the default config (configs/default.yaml) as
``pipelines.synthetic.SyntheticDataset`` plans them, rendered as their crop regions (RGB pass only). The
reference of each crop is rendered once at 512 spp without denoising under the settings of commit a60285b
(4 bounces) and cached under ``out/render_quality_ref/``. Quality is measured on the object region (reference
alpha > 0.5) of the straight-alpha sRGB uint8 image: PSNR over all object pixels of the set and the mean
SSIM (Gaussian window, sigma 1.5, on luma) over object pixels.

Every variant renders every crop in turn (crop 0 in variants A, B, ..., then crop 1, ...), so the load of
other processes falls on all variants alike; speed is reported as the ratio of each variant's total RGB time
to the first variant's.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402

from xsection_toolkit.blender_addon.renderer import BlenderRenderer  # noqa: E402
from xsection_toolkit.dataset_spec.config import load_config  # noqa: E402
from xsection_toolkit.pipelines.synthetic import SyntheticDataset  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
REF_DIR = ROOT / "out" / "render_quality_ref"
REF_SAMPLES = 512

#: The RGB settings of commit a60285b (Blender's defaults where it set none).
LEGACY = {"max_bounces": 4, "adaptive_threshold": 0.0, "light_tree": True, "denoise_quality": "high",
          "denoise_prefilter": "accurate", "denoise_guides": "albedo_normal"}
_FAST_PF = {**LEGACY, "denoise_prefilter": "fast"}
#: RenderSettings overrides of each variant that can be named on the command line.
VARIANTS: dict[str, dict] = {
    "default": {},
    "legacy": LEGACY,
    "prefilter-fast": _FAST_PF,
    "prefilter-none": {**LEGACY, "denoise_prefilter": "none"},
    "quality-balanced": {**_FAST_PF, "denoise_quality": "balanced"},
    "quality-fast": {**_FAST_PF, "denoise_quality": "fast"},
    "guides-albedo": {**_FAST_PF, "denoise_guides": "albedo"},
    "guides-none": {**LEGACY, "denoise_guides": "none"},
    "no-light-tree": {**_FAST_PF, "light_tree": False},
    "bounces-2": {**_FAST_PF, "max_bounces": 2},
    "adaptive-0.05": {**_FAST_PF, "adaptive_threshold": 0.05},
    "spp-8": {**_FAST_PF, "samples": 8},
    "spp-24": {**_FAST_PF, "samples": 24},
    # On top of the guides unfiltered (prefilter none):
    "none+quality-fast": {**LEGACY, "denoise_prefilter": "none", "denoise_quality": "fast"},
    "none+quality-balanced": {**LEGACY, "denoise_prefilter": "none", "denoise_quality": "balanced"},
    "none+bounces-2": {**LEGACY, "denoise_prefilter": "none", "max_bounces": 2},
    "none+guides-albedo": {**LEGACY, "denoise_prefilter": "none", "denoise_guides": "albedo"},
    "none+adaptive-0.02": {**LEGACY, "denoise_prefilter": "none", "adaptive_threshold": 0.02},
    # On top of the config defaults: Cycles' sampling pattern, and fewer samples with it.
    "auto-pattern": {"sampling_pattern": "auto"},
    "blue-noise": {"sampling_pattern": "blue_noise"},
    "blue-noise-spp-14": {"sampling_pattern": "blue_noise", "samples": 14},
    "blue-noise-spp-12": {"sampling_pattern": "blue_noise", "samples": 12},
    "blue-noise-spp-10": {"sampling_pattern": "blue_noise", "samples": 10},
    "blue-noise-spp-8": {"sampling_pattern": "blue_noise", "samples": 8},
    "spp-14": {"samples": 14},
    "spp-12": {"samples": 12},
    "spp-10": {"samples": 10},
}
#: The reference: many samples, no denoiser, the settings of commit a60285b.
REFERENCE = {**LEGACY, "samples": REF_SAMPLES, "denoise": False}


def luma(rgb: np.ndarray) -> np.ndarray:
    return rgb.astype(np.float64) @ np.array([0.2126, 0.7152, 0.0722])


def ssim_map(a: np.ndarray, b: np.ndarray, sigma: float = 1.5) -> np.ndarray:
    """(h, w) float64 SSIM of two (h, w) images in [0, 255] (Wang et al. 2004 constants)."""
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    f = lambda x: ndimage.gaussian_filter(x, sigma, mode="reflect")  # noqa: E731
    mu_a, mu_b = f(a), f(b)
    va, vb, cov = f(a * a) - mu_a ** 2, f(b * b) - mu_b ** 2, f(a * b) - mu_a * mu_b
    return ((2 * mu_a * mu_b + c1) * (2 * cov + c2)) / ((mu_a ** 2 + mu_b ** 2 + c1) * (va + vb + c2))


def quality(images: list[np.ndarray], refs: list[tuple[np.ndarray, np.ndarray]]) -> tuple[float, float]:
    """(PSNR dB over all object pixels, mean SSIM over object pixels) of ``images`` against ``refs``."""
    sq, n, ssim = 0.0, 0, []
    for img, (ref, alpha) in zip(images, refs):
        mask = alpha > 0.5
        d = img[mask].astype(np.float64) - ref[mask].astype(np.float64)
        sq += float((d ** 2).sum())
        n += d.size
        ssim.append(ssim_map(luma(img), luma(ref))[mask])
    mse = sq / max(n, 1)
    psnr = 10 * np.log10(255.0 ** 2 / mse) if mse > 0 else float("inf")
    return psnr, float(np.concatenate(ssim).mean())


def reference_path(index: int, scene) -> Path:
    """Cache file of a crop's reference, keyed by what it shows (camera, objects, lights, seed, region)."""
    r = scene.render
    d = {"camera": [scene.camera.K.tolist(), scene.camera.width, scene.camera.height,
                    np.asarray(scene.world_from_camera).tolist(), scene.clip_start, scene.clip_end],
         "objects": [[str(o.mesh), np.asarray(o.world_from_object).tolist(), o.name,
                      str(o.texture) if o.texture else None, o.material] for o in scene.objects],
         "lights": [[li.type, np.asarray(li.position).tolist(), list(li.color), li.intensity, li.radius,
                     None if li.target is None else np.asarray(li.target).tolist()] for li in scene.lights],
         "render": [r.seed, list(r.crop) if r.crop else None, list(r.world_color), r.world_strength]}
    key = hashlib.sha256(json.dumps([d, REF_SAMPLES], sort_keys=True).encode()).hexdigest()
    return REF_DIR / f"{index:04d}_{key[:12]}.npz"


def reference(renderer, ds, index: int, scene) -> tuple[np.ndarray, np.ndarray]:
    path = reference_path(index, scene)
    if path.exists():
        with np.load(path) as f:
            return f["rgb"], f["alpha"]
    res = renderer.render(dataclasses.replace(scene, render=dataclasses.replace(scene.render, **REFERENCE)), ("rgb",))
    REF_DIR.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, rgb=res.rgb, alpha=res.alpha)
    tmp.rename(path)
    return res.rgb, res.alpha


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--crops", type=int, default=24)
    ap.add_argument("--variants", nargs="+", default=["default"], choices=sorted(VARIANTS))
    ap.add_argument("--name", default="render_quality", help="result file name under benchmarks/results/")
    args = ap.parse_args()
    ds = SyntheticDataset(load_config(ROOT / "configs/default.yaml"))
    scenes = [ds.scene(ds.plan(i)) for i in range(args.crops)]
    renderer = BlenderRenderer()
    t = time.perf_counter()
    refs = [reference(renderer, ds, i, sc) for i, sc in enumerate(scenes)]
    print(f"references ready in {time.perf_counter() - t:.0f} s", flush=True)
    renderer.render(scenes[0], ("rgb",))  # warm
    images = {v: [] for v in args.variants}
    seconds = {v: [] for v in args.variants}
    for sc in scenes:
        for v in args.variants:
            s = dataclasses.replace(sc, render=dataclasses.replace(sc.render, **VARIANTS[v]))
            t = time.perf_counter()
            res = renderer.render(s, ("rgb",))
            seconds[v].append(time.perf_counter() - t)
            images[v].append(res.rgb)
    renderer.close()
    areas = [(s.render.crop[2] - s.render.crop[0]) * (s.render.crop[3] - s.render.crop[1]) for s in scenes]
    obj_px = sum(int((a > 0.5).sum()) for _, a in refs)
    first = args.variants[0]
    rows = [f"{args.crops} default-config crops (samples 0..{args.crops - 1}, crop regions of median "
            f"{statistics.median(areas):.0f} px, {obj_px} object pixels in all), RGB pass only; reference "
            f"{REF_SAMPLES} spp without denoising (4 bounces). Variants interleaved crop by crop.", "",
            "| variant | settings | ms per crop (median) | time vs first | PSNR object (dB) | SSIM object |",
            "|---|---|---|---|---|---|"]
    for v in args.variants:
        psnr, ssim = quality(images[v], refs)
        ratio = sum(seconds[v]) / sum(seconds[first])
        rows.append(f"| {v} | {json.dumps(VARIANTS[v]) if VARIANTS[v] else 'config defaults'} | "
                    f"{1000 * statistics.median(seconds[v]):.0f} | {ratio:.2f} | {psnr:.2f} | {ssim:.4f} |")
        print(rows[-1], flush=True)
    write_result(args.name, "Render quality against a 512-spp reference (default-config crops)", rows)


if __name__ == "__main__":
    main()
