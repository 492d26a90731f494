"""A textured tabletop rendered with NumPy for the odometry tests and ``benchmarks/bench_odometry.py``.

Analytic depth of two spheres and two boxes on a plane (``fusion.synthetic``); the colour is a function of the
world point (smooth waves and a 4 cm checker), so it moves with the scene as real texture does. The camera orbits
the objects at 0.55 m, 35 degrees above the table, looking at them.
"""

from __future__ import annotations

import numpy as np

from xsection_toolkit.dataset_spec.camera import backproject, transform_points
from xsection_toolkit.fusion.synthetic import Box, Plane, Sphere, orbit_poses, render


def z_turn(deg: float, t) -> np.ndarray:
    """(4, 4) rigid: a turn of ``deg`` about z, then the translation ``t`` (3,) m."""
    a = np.radians(deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = t
    return T


SPHERES = [Sphere((0.0, 0.0, 0.05), 0.05), Sphere((-0.12, 0.08, 0.035), 0.035)]
BOXES = [Box((0.04, 0.03, 0.06), z_turn(20, (0.1, -0.06, 0.06))),
         Box((0.05, 0.05, 0.02), z_turn(-35, (-0.05, -0.12, 0.02)))]
TABLE = [Plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))]


def intrinsics(width: int = 160) -> np.ndarray:
    """(3, 3) K of a 4:3 camera ``width`` px wide (fx = fy = 0.8125 width, about 63 degrees across)."""
    f = 0.8125 * width
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (width * 3 // 4 - 1) / 2], [0.0, 0.0, 1.0]])


def texture(p: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 colour of (..., 3) world points: smooth waves for the photometric gradient, a 4 cm checker."""
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    waves = np.stack([np.sin(31 * x + 5 * z) * np.cos(27 * y), np.sin(17 * x - 23 * y + 41 * z),
                      np.cos(13 * x + 37 * y - 19 * z)], -1)
    cell = (np.floor(x * 25) + np.floor(y * 25) + np.floor(z * 25)) % 2
    return np.clip(128 + 70 * waves + 40 * (cell[..., None] - 0.5), 0, 255).astype(np.uint8)


def tabletop(n: int, step_deg: float = 3.75, width: int = 160):
    """``n`` frames on the orbit, ``step_deg`` apart: (rgb list of (H, W, 3) uint8, depth list of (H, W) float32
    m, labels list of (H, W) int32 with the table 0, true world_from_camera list of (4, 4), K (3, 3))."""
    K = intrinsics(width)
    height = width * 3 // 4
    poses = orbit_poses((0.0, 0.0, 0.03), 0.55, round(360 / step_deg), elevation_deg=35.0)[:n]
    rgbs, depths, labels = [], [], []
    objects = len(SPHERES) + len(BOXES)
    for T in poses:
        f = render(K, width, height, T, spheres=SPHERES, boxes=BOXES, planes=TABLE)
        world = transform_points(T, backproject(f.depth, K).reshape(-1, 3)).reshape(height, width, 3)
        rgbs.append(np.where((f.depth > 0)[..., None], texture(world), 0).astype(np.uint8))
        depths.append(f.depth)
        labels.append(np.where(f.instance <= objects, f.instance, 0))  # the table is background
    return rgbs, depths, labels, poses, K


def surface_distance(points: np.ndarray) -> np.ndarray:
    """(N,) metres from world points (N, 3) to the nearest object surface (the analytic primitives)."""
    d = [np.abs(np.linalg.norm(points - np.asarray(s.center), axis=1) - s.radius) for s in SPHERES]
    for b in BOXES:
        local = transform_points(np.linalg.inv(b.world_from_box), points)
        q = np.abs(local) - np.asarray(b.half_extents)
        d.append(np.abs(np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)))
    return np.min(d, axis=0)
