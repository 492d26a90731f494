"""Analytic depth and thickness of spheres, boxes and planes (test scenes and benchmarks, no renderer needed).

Every ray is the pixel-centre ray of :func:`xsection_toolkit.dataset_spec.camera.pixel_rays`, scaled so that its z is 1: the ray
parameter ``s`` of a hit *is* the planar depth of that hit, and a thickness is a difference of two such
parameters, i.e. ``z_exit - z_entry`` along the same pixel ray, exactly the project's thickness convention.

Only hits in front of the camera count (``s > 0``); a camera inside a primitive does not see it. The thickness of
a pixel is that of the primitive it sees first (the first exit of the same object; later surfaces are ignored by
design). Planes are surfaces without an interior: their pixels get depth and thickness 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from xsection_toolkit.dataset_spec.camera import check_intrinsics, check_pose, invert_rigid, look_at, pixel_rays
from xsection_toolkit.dataset_spec.intersections import ray_box_interval


@dataclass(frozen=True)
class Sphere:
    """A solid sphere: ``center`` (3,) metres in the world frame, ``radius`` metres."""

    center: tuple
    radius: float


@dataclass(frozen=True)
class Box:
    """A solid box: ``half_extents`` (3,) metres along its own axes, placed by a rigid ``world_from_box`` (4, 4)."""

    half_extents: tuple
    world_from_box: np.ndarray = field(default_factory=lambda: np.eye(4))


@dataclass(frozen=True)
class Plane:
    """An infinite plane through ``point`` (3,) with normal ``normal`` (3,), world frame; a surface, no interior."""

    point: tuple
    normal: tuple


@dataclass
class Frame:
    """One synthetic RGB-D-T frame.

    - ``depth``: (H, W) float32 planar depth in metres, 0 where the ray hits nothing.
    - ``thickness``: (H, W) float32 metres, ``z_exit - z_entry`` of the first primitive hit, 0 on planes and
      background.
    - ``instance``: (H, W) int32, 1-based index of the primitive hit in the order spheres, boxes, planes; 0 = none.
    - ``K`` (3, 3) float64 and ``world_from_camera`` (4, 4) float64 as passed in.
    """

    depth: np.ndarray
    thickness: np.ndarray
    instance: np.ndarray
    K: np.ndarray
    world_from_camera: np.ndarray


def _sphere_hits(o, d, sphere):
    """Ray parameters (entry, exit) of rays ``o + s d`` through a sphere; NaN where missed. o (3,), d (N, 3)."""
    c = np.asarray(sphere.center, dtype=np.float64) - o
    a = np.einsum("ij,ij->i", d, d)
    b = d @ c
    disc = b * b - a * (c @ c - float(sphere.radius) ** 2)
    with np.errstate(invalid="ignore"):
        root = np.sqrt(disc)
    s0, s1 = (b - root) / a, (b + root) / a
    miss = ~(disc > 0)
    s0[miss] = np.nan
    s1[miss] = np.nan
    return s0, s1


def _box_hits(o, d, box):
    """Slab-method ray parameters (entry, exit) through an oriented box; NaN where missed."""
    Ti = invert_rigid(box.world_from_box, "Box.world_from_box")
    ob = Ti[:3, :3] @ o + Ti[:3, 3]
    db = d @ Ti[:3, :3].T
    h = np.asarray(box.half_extents, dtype=np.float64)
    # A ray in a face's plane (0 / 0) leaves that axis out rather than missing (nan="skip").
    lo, hi, _ = ray_box_interval(ob, -h, h, direction=db.T, nan="skip")
    miss = ~(hi > lo)
    lo[miss] = np.nan
    hi[miss] = np.nan
    return lo, hi


def _plane_hits(o, d, plane):
    n = np.asarray(plane.normal, dtype=np.float64)
    p = np.asarray(plane.point, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = ((p - o) @ n) / (d @ n)
    s[~np.isfinite(s)] = np.nan
    return s, s


def render(K, width, height, world_from_camera, spheres=(), boxes=(), planes=()) -> Frame:
    """Render analytic depth / thickness / instance images of the given primitives.

    ``K`` (3, 3) pixels, ``width``/``height`` pixels, ``world_from_camera`` (4, 4) metres (OpenCV axes).
    Returns a :class:`Frame`.
    """
    K = np.asarray(K, dtype=np.float64)
    check_intrinsics(K, width, height, where="render")
    T = check_pose(world_from_camera, "world_from_camera")
    rays = pixel_rays(K, width, height).reshape(-1, 3)
    o = T[:3, 3]
    d = rays @ T[:3, :3].T  # world-frame directions, still parameterised by camera-frame z
    n = d.shape[0]
    best = np.full(n, np.inf)
    thick = np.zeros(n)
    inst = np.zeros(n, dtype=np.int32)
    prims = [(_sphere_hits, s, True) for s in spheres] + [(_box_hits, b, True) for b in boxes]
    prims += [(_plane_hits, p, False) for p in planes]
    for index, (hit, prim, solid) in enumerate(prims, start=1):
        s0, s1 = hit(o, d, prim)
        ok = (s0 > 0) & (s0 < best)
        best[ok] = s0[ok]
        thick[ok] = (s1 - s0)[ok] if solid else 0.0
        inst[ok] = index
    depth = np.where(np.isfinite(best), best, 0.0)
    return Frame(
        depth=depth.reshape(height, width).astype(np.float32),
        thickness=thick.reshape(height, width).astype(np.float32),
        instance=inst.reshape(height, width),
        K=K,
        world_from_camera=T,
    )


def render_intervals(K, width, height, world_from_camera, layers, spheres=(), boxes=()) -> np.ndarray:
    """The first ``layers`` solid intervals along each pixel ray: (height, width, layers, 2) float32 metres, planar z
    ``(z_entry, z_exit)`` sorted front to back, ``(0, 0)`` where there is none (the layout of
    ``TSDFVolume.integrate(intervals_m=...)`` and of a render's ``layers``).

    The intervals are those of the union of the solids: overlapping spheres and boxes merge into one interval,
    touching ones stay two. Only solids wholly in front of the camera count (entry > 0), as in :func:`render`;
    grazing hits whose entry and exit round to the same float32 are no interval. Planes have no interior and are
    not taken.
    """
    K = np.asarray(K, dtype=np.float64)
    check_intrinsics(K, width, height, where="render_intervals")
    T = check_pose(world_from_camera, "world_from_camera")
    if isinstance(layers, bool) or not isinstance(layers, (int, np.integer)) or layers < 1:
        raise ValueError(f"layers: must be an integer >= 1, got {layers!r}")
    rays = pixel_rays(K, width, height).reshape(-1, 3)
    o = T[:3, 3]
    d = rays @ T[:3, :3].T
    hits = [_sphere_hits(o, d, s) for s in spheres] + [_box_hits(o, d, b) for b in boxes]
    out = np.zeros((len(d), layers, 2), np.float32)
    if not hits:
        return out.reshape(height, width, layers, 2)
    entry = np.stack([h[0] for h in hits], axis=1).astype(np.float32)  # NaN where missed
    exit_ = np.stack([h[1] for h in hits], axis=1).astype(np.float32)
    for r in np.flatnonzero(np.any(entry > 0, axis=1)):
        merged = []
        for a, b in sorted((a, b) for a, b in zip(entry[r], exit_[r]) if a > 0 and b > a):
            if merged and a < merged[-1][1]:
                merged[-1][1] = max(merged[-1][1], b)
            else:
                merged.append([a, b])
        for k, (a, b) in enumerate(merged[:layers]):
            out[r, k] = (a, b)
    return out.reshape(height, width, layers, 2)


def orbit_poses(target, radius, n, elevation_deg=30.0, up=(0.0, 0.0, 1.0), start_deg=0.0) -> list[np.ndarray]:
    """``n`` (4, 4) ``world_from_camera`` poses on a circle of ``radius`` metres around ``target``, looking at it.

    The circle lies ``elevation_deg`` above the plane through ``target`` normal to ``up`` (world z by default).
    """
    target = np.asarray(target, dtype=np.float64)
    up = np.asarray(up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    a = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(up, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    el = np.deg2rad(elevation_deg)
    poses = []
    for i in range(n):
        az = np.deg2rad(start_deg) + 2.0 * np.pi * i / n
        eye = target + radius * (np.cos(el) * (np.cos(az) * e1 + np.sin(az) * e2) + np.sin(el) * up)
        poses.append(look_at(eye, target, up))
    return poses
