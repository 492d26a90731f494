"""Analytic ellipsoid crops written as a real shard dataset: for tests, benchmarks and smoke runs.

Each sample is one randomly posed ellipsoid in front of a tilted background plane, seen by a pinhole camera at
crop resolution. Per pixel ray ``s * d`` (``d_z = 1``, so ``s`` is planar depth) the two roots of the ellipsoid
quadric give entry and exit: depth = entry (where hit, else the plane), thickness = exit - entry, mask = hit.
This is exactly the paper's thickness (first surface to first exit, projected on the optical axis).

With ``occluder`` a second, smaller ellipsoid floats between the camera and the first, off to one side, so the
target is partly hidden: ``mask`` is its visible part, ``amodal_mask`` all of it, and ``layers`` the solid
intervals of both along each ray.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.dataset_spec.crop import CROP_SIZE


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _ellipsoid_hits(d: np.ndarray, centre: np.ndarray, axes: np.ndarray, R: np.ndarray):
    """(hit (H, W) bool, entry, exit (H, W) float64 planar z) of rays ``s * d`` against an ellipsoid."""
    a = (d @ R) / axes                      # ray direction in the unit-sphere frame
    b = (-centre @ R) / axes                # camera origin in the same frame
    qa, qb, qc = (a * a).sum(-1), (a * b).sum(-1), (b * b).sum() - 1.0
    disc = qb * qb - qa * qc
    root = np.sqrt(np.maximum(disc, 0))
    return disc > 0, (-qb - root) / qa, (-qb + root) / qa


def ellipsoid_crop(rng: np.random.Generator, width: int = CROP_SIZE[0], height: int = CROP_SIZE[1], focal: float = 300.0,
                   hole_fraction: float = 0.0, occluder: bool = False, layers: int = 1) -> dict:
    """One analytic crop.

    Returns
    -------
    dict with ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) float32 m, ``mask`` (H, W) uint8,
    ``thickness`` (H, W) float32 m, ``K`` (3, 3) float64 crop intrinsics, ``R`` (3, 3), ``centre`` (3,) m,
    ``axes`` (3,) m; with ``occluder`` also ``amodal_mask`` (H, W) uint8, ``occluded_fraction`` float32 and
    ``occluder`` (its centre and axes); with ``layers`` > 1 ``layers`` (layers, 2, H, W) float32 m.
    """
    K = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1.0]])
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    d = np.stack([(u - K[0, 2]) / focal, (v - K[1, 2]) / focal, np.ones_like(u)], axis=-1)
    z = rng.uniform(0.6, 1.1)
    centre = np.array([rng.uniform(-0.05, 0.05) * z, rng.uniform(-0.04, 0.04) * z, z])
    axes = rng.uniform(0.03, 0.11, size=3)
    R = _random_rotation(rng)
    amodal, entry, exit_ = _ellipsoid_hits(d, centre, axes, R)
    hit = amodal
    extra: dict = {}
    intervals = [(amodal, entry, exit_)]
    if occluder:
        # A sphere-bounded occluder: in front of the target's bounding sphere, so the solids never overlap.
        o_axes = rng.uniform(0.02, 0.06, size=3)
        side = rng.uniform(0.3, 1.0) * (axes.max() + o_axes.max()) * rng.choice([-1, 1], size=2)
        o_z = z - axes.max() - o_axes.max() - rng.uniform(0.01, 0.1)
        o_centre = np.array([centre[0] * o_z / z + side[0] * 0.5, centre[1] * o_z / z + side[1] * 0.5, o_z])
        o_hit, o_entry, o_exit = _ellipsoid_hits(d, o_centre, o_axes, _random_rotation(rng))
        hit = amodal & ~o_hit
        intervals.insert(0, (o_hit, o_entry, o_exit))
        extra = {"amodal_mask": amodal.astype(np.uint8),
                 "occluded_fraction": np.float32(1 - hit.sum() / max(amodal.sum(), 1)),
                 "occluder": {"centre": o_centre.tolist(), "axes": o_axes.tolist()}}
    first = np.zeros(amodal.shape, bool)
    near = np.zeros(amodal.shape)
    for h, e, _ in intervals:  # nearest surface of any solid
        take = h & (~first | (e < near))
        near = np.where(take, e, near)
        first |= h
    if layers > 1:
        stack = np.zeros((layers, 2, *amodal.shape), np.float32)
        count = np.zeros(amodal.shape, int)
        for h, e, x in sorted(intervals, key=lambda t: float(np.median(t[1][t[0]])) if t[0].any() else np.inf):
            for k in range(layers):
                put = h & (count == k)
                stack[k, 0][put], stack[k, 1][put] = e[put], x[put]
            count += h
        extra["layers"] = stack

    plane_z = rng.uniform(1.3, 2.2)
    slope = rng.uniform(-0.3, 0.3, size=2)
    background = plane_z + slope[0] * d[..., 0] * plane_z + slope[1] * d[..., 1] * plane_z
    depth = np.where(first, near, background).astype(np.float32)
    thickness = np.where(hit, exit_ - entry, 0.0).astype(np.float32)
    if hole_fraction > 0:
        depth[rng.random(depth.shape) < hole_fraction] = 0.0

    # Lambert-like darkening with distance behind the nearest point, so RGB carries some shape cue.
    zmin = entry[hit].min() if hit.any() else 0.0
    shade = np.clip(1.0 - (np.where(hit, entry, zmin) - zmin) / 0.15, 0.3, 1.0)[..., None]
    colour = rng.uniform(40, 255, size=3)
    bg = rng.uniform(30, 200, size=3) + rng.normal(0, 10, size=(height, width, 3))
    rgb = np.where(hit[..., None], colour * shade, bg)
    rgb = np.where((first & ~hit)[..., None], 128.0, rgb)  # the occluder is grey
    return {"rgb": np.clip(rgb, 0, 255).astype(np.uint8), "depth": depth, "mask": hit.astype(np.uint8),
            "thickness": thickness, "K": K, "R": R, "centre": centre, "axes": axes, **extra}


def _sample_record(crop: dict, index: int, seed: int, split: int, width: int, height: int) -> dict:
    world_from_object = np.eye(4)
    world_from_object[:3, :3], world_from_object[:3, 3] = crop["R"], crop["centre"]
    return {
        "rgb": crop["rgb"], "depth": crop["depth"], "mask": crop["mask"], "thickness": crop["thickness"],
        "object_id": 0, "crop_box": np.array([0.0, 0.0, width, height]), "K": crop["K"],
        "image_size": np.array([width, height], dtype=np.int32), "world_from_camera": np.eye(4),
        "world_from_object": world_from_object, "background_id": -1, "seed": seed, "sample_index": index,
        "split": split, "visible_px": int(crop["mask"].sum()), "sequence": -1, "frame": -1,
        "align_median_m": np.float32(np.nan), "align_p90_m": np.float32(np.nan),
        "params": {"toy": "ellipsoid", "axes": crop["axes"].tolist(),
                   **({"distractors": [crop["occluder"]]} if "occluder" in crop else {})},
        **{k: crop[k] for k in ("amodal_mask", "occluded_fraction", "layers") if k in crop},
    }


def write_toy_dataset(root: str | Path, num_shards: int = 2, per_shard: int = 20, val_every: int = 10,
                      seed: int = 0, width: int = CROP_SIZE[0], height: int = CROP_SIZE[1], hole_fraction: float = 0.0,
                      split: str | None = None, occluder: bool = False, layers: int = 1) -> Path:
    """Write ``num_shards`` shards of ``per_shard`` ellipsoid crops plus the manifest; every ``val_every``-th
    sample is in the val split (0: none), or all of them in ``split`` (a name of ``SPLITS``) if given. Returns ``root``.

    The crops depend only on ``seed`` and the sample index, so two folders written with the same seed and
    different ``split`` hold the same crops (e.g. to measure overfitting on the training crops themselves).
    ``occluder`` and ``layers`` add the optional fields (see :func:`ellipsoid_crop`)."""
    root = Path(root)
    entries = []
    for s in range(num_shards):
        records = []
        for r in range(per_shard):
            index = s * per_shard + r
            sample_seed = seed * 1_000_003 + index
            crop = ellipsoid_crop(np.random.default_rng(sample_seed), width, height, hole_fraction=hole_fraction,
                                  occluder=occluder, layers=layers)
            in_val = bool(val_every) and index % val_every == val_every - 1
            code = spec.SPLITS.index(split) if split else int(in_val)
            records.append(_sample_record(crop, index, sample_seed, code, width, height))
        name = spec.shard_name(s)
        attrs = {"source": "synthetic", "config_hash": spec.config_hash({"toy": seed}), "tool_version": "toy",
                 "blender_version": "none (analytic)", "shard_index": s, "object_names": '["ellipsoid"]',
                 "num_items": per_shard}  # one crop per item, as the shard engine records it
        digest = spec.write_shard(root / spec.SHARD_DIR / name, records, attrs, width, height)
        entries.append({"file": name, "num_samples": per_shard, "sha256": digest,
                        "splits": spec.split_counts(np.array([rec["split"] for rec in records]))})
    manifest = {"spec_version": spec.SPEC_VERSION, "shards": entries, "object_names": ["ellipsoid"],
                "crop_width": width, "crop_height": height, "source": "synthetic (analytic ellipsoids)",
                "num_samples": num_shards * per_shard}
    spec.write_json_atomic(root / spec.MANIFEST, manifest)
    return root
