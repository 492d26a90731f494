"""A dataset at a glance: a contact sheet of random samples and summary statistics (samples per object and
split, the thickness histogram, and the clipped fraction of the crops' RGB: how much of each crop is pure white
in some channel, which a burnt-out exposure shows as)."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np

from xsection_toolkit.dataset_spec import preview
from xsection_toolkit.dataset_spec import shards as spec


def write_preview(root: Path, count: int = 12, seed: int = 0, out_dir: Path | None = None) -> list[Path]:
    """``previews/contact_sheet.png`` (RGB | depth | silhouette | thickness per row, then where the shard has them
    the amodal silhouette with its occluded part in orange and the second solid interval's length), ``stats.json``
    and a thickness histogram PNG; returns the written paths."""
    import cv2
    import h5py

    root = Path(root)
    out_dir = Path(out_dir) if out_dir else root / "previews"
    manifest = spec.read_manifest(root)
    locations = spec.sample_locations(root)
    if not locations:
        raise spec.SpecError(f"{root}: the dataset has no samples")
    rng = np.random.default_rng(seed)
    pick = sorted(rng.choice(len(locations), size=min(count, len(locations)), replace=False))
    names = manifest["object_names"]
    rows = []
    handles: dict = {}
    try:
        for i in pick:
            path, row = locations[i]
            h5 = handles.setdefault(path, h5py.File(path, "r"))
            optional = [k for k in ("amodal_mask", "occluded_fraction", "layers") if k in h5]
            s = spec.read_sample(h5, row, ["rgb", "depth", "mask", "thickness", "object_id", "split", *optional])
            valid = s["depth"][s["depth"] > 0]
            lo, hi = (np.percentile(valid, 2), np.percentile(valid, 98)) if valid.size else (0, 1)
            t_max = max(float(s["thickness"].max()), 1e-3)
            tiles = [s["rgb"], preview.colorize(s["depth"], lo, hi), preview.mask_image(s["mask"]),
                     preview.colorize(s["thickness"], 0.0, t_max)]
            if "amodal_mask" in s:
                tiles.append(preview.amodal_image(s["mask"], s["amodal_mask"]))
            if "layers" in s:  # what lies behind the first wall: the second interval along each ray
                second = np.where(s["layers"][1, 1] > 0, s["layers"][1, 1] - s["layers"][1, 0], 0.0)
                tiles.append(preview.colorize(second.astype(np.float32), 0.0, max(float(second.max()), 1e-3)))
            tiles = [cv2.resize(t, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST) for t in tiles]
            tiles[0] = preview.label(tiles[0], f"{names[int(s['object_id'])]} ({spec.SPLITS[int(s['split'])]})")
            # Each row has its own ranges, so each colour-mapped tile carries its bar (mm).
            tiles[1] = preview.with_colorbar(preview.label(tiles[1], f"depth {1000 * lo:.0f}-{1000 * hi:.0f} mm"), lo, hi)
            tiles[3] = preview.with_colorbar(preview.label(tiles[3], f"thickness 0-{1000 * t_max:.0f} mm"), 0.0, t_max)
            k = 4
            if "amodal_mask" in s:
                occluded = f" {100 * float(s['occluded_fraction']):.0f}% hidden" if "occluded_fraction" in s else ""
                tiles[k] = preview.label(tiles[k], f"amodal{occluded}")
                k += 1
            if "layers" in s:
                l_max = max(float((s["layers"][1, 1] - s["layers"][1, 0]).max()), 1e-3)
                tiles[k] = preview.with_colorbar(preview.label(tiles[k], f"layer 1 0-{1000 * l_max:.0f} mm"), 0.0, l_max)
            rows.append(preview.hstack(tiles))
        stats = _stats(root, names)
    finally:
        for h in handles.values():
            h.close()
    sheet = out_dir / "contact_sheet.png"
    preview.write_png(sheet, preview.vstack(rows))
    hist = out_dir / "thickness_histogram.png"
    preview.write_png(hist, _histogram_image(np.array(stats.pop("_hist")), stats["thickness_histogram_edges_mm"]))
    stats_path = out_dir / "stats.json"
    spec.write_json_atomic(stats_path, stats)
    return [sheet, hist, stats_path]


#: Rows of ``rgb`` read at once for the clipped fraction (bounds the memory of a large shard).
RGB_CHUNK = 256


def clipped_fraction(rgb: np.ndarray) -> np.ndarray:
    """(N,) float64: the fraction of each crop's pixels at 255 in any channel, in [0, 1].

    rgb : (N, H, W, 3) uint8 crops. A channel at the top of the range carries no shading any more (the scene was
    brighter than the exposure, or a highlight), whatever the other two channels hold.
    """
    rgb = np.asarray(rgb)
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be (N, H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    return (rgb == 255).any(axis=-1).mean(axis=(1, 2), dtype=np.float64) if rgb.size else np.zeros(len(rgb))


def shard_clipped_fraction(h5) -> np.ndarray:
    """(N,) float64 :func:`clipped_fraction` of an open shard's ``rgb`` (N, H, W, 3) uint8, read in chunks."""
    ds = h5["rgb"]
    return np.concatenate([clipped_fraction(ds[i:i + RGB_CHUNK]) for i in range(0, len(ds), RGB_CHUNK)] or
                          [np.zeros(0)])


def clipped_summary(fractions: np.ndarray) -> dict:
    """Median, mean, 90th percentile and maximum of per-crop clipped fractions (N,) (all 0 for none)."""
    f = np.asarray(fractions, np.float64)
    if not f.size:
        return {"median": 0.0, "mean": 0.0, "p90": 0.0, "max": 0.0, "crops": 0}
    return {"median": float(np.median(f)), "mean": float(f.mean()), "p90": float(np.percentile(f, 90)),
            "max": float(f.max()), "crops": int(f.size)}


def _stats(root: Path, names: list[str]) -> dict:
    import h5py

    per_object: Counter = Counter()
    splits: Counter = Counter()
    edges = np.linspace(0, 300, 31)  # mm
    hist = np.zeros(len(edges) - 1, np.int64)
    t_sum, t_n = 0.0, 0
    clipped = []
    for path in spec.shard_paths(root):
        with h5py.File(path, "r") as h5:
            clipped.append(shard_clipped_fraction(h5))
            ids = h5["object_id"][()]
            per_object.update(names[int(i)] for i in ids)
            splits.update(spec.SPLITS[int(s)] for s in h5["split"][()])
            for r in range(len(ids)):
                t = h5["thickness"][r]
                m = h5["mask"][r] > 0
                v = t[m & (t > 0)] * 1000
                hist += np.histogram(np.clip(v, 0, edges[-1] - 1e-6), edges)[0]
                t_sum += float(v.sum())
                t_n += v.size
    return {"samples_per_object": dict(per_object), "samples_per_split": dict(splits),
            "mean_thickness_mm": t_sum / max(t_n, 1), "object_pixels": t_n,
            "rgb_clipped_fraction": clipped_summary(np.concatenate(clipped) if clipped else np.zeros(0)),
            "thickness_histogram_edges_mm": edges.tolist(), "thickness_histogram": hist.tolist(), "_hist": hist.tolist()}


def _histogram_image(hist: np.ndarray, edges: list, width: int = 480, height: int = 200) -> np.ndarray:
    import cv2

    img = np.full((height, width, 3), 255, np.uint8)
    top = max(int(hist.max()), 1)
    bw = (width - 40) / len(hist)
    for i, h in enumerate(hist):
        x0 = int(30 + i * bw)
        y = int((height - 30) * (1 - h / top)) + 10
        cv2.rectangle(img, (x0, y), (int(x0 + bw) - 1, height - 20), (70, 110, 200), -1)
    cv2.putText(img, f"object-pixel thickness, 0-{edges[-1]:.0f} mm (peak {top} px)", (30, height - 5),
                cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def cli_add_arguments(p) -> None:
    """Add the ``xsection preview`` options to the argparse parser ``p``."""
    p.add_argument("dataset", help="dataset folder (with manifest.json)")
    p.add_argument("--count", type=int, default=12, help="samples on the contact sheet (default 12)")
    p.add_argument("--seed", type=int, default=0, help="which random samples (default 0)")
    p.add_argument("--out", help="output folder (default DATASET/previews)")


def cli_run(args) -> int:
    """Run ``xsection preview`` with parsed ``args`` and print what was written; returns the exit status."""
    for path in write_preview(Path(args.dataset), args.count, args.seed, Path(args.out) if args.out else None):
        print(f"wrote {path}")
    stats = json.loads((Path(args.out) if args.out else Path(args.dataset) / "previews").joinpath("stats.json").read_text())
    print(f"samples per split: {stats['samples_per_split']}; mean object thickness {stats['mean_thickness_mm']:.1f} mm")
    c = stats["rgb_clipped_fraction"]
    print(f"RGB pixels at 255 in some channel, per crop: median {100 * c['median']:.1f} %, mean {100 * c['mean']:.1f} %, "
          f"p90 {100 * c['p90']:.1f} %, max {100 * c['max']:.1f} %")
    return 0
