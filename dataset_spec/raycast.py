"""A CPU ray-cast reference renderer (trimesh): the independent oracle for depth, instance, thickness and layers.

It follows the same definitions as the render core, computed a different way: along each pixel ray the
entry is the nearest hit of any mesh, the exit is the first back-facing hit after it, and thickness is
``z_exit - z_entry`` (planar). It is slow (rtree queries), so it suits tests, fixtures and small regions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from xsection_toolkit.dataset_spec.camera import pixel_rays


@dataclass
class RaycastResult:
    """(h, w) arrays of the region: ``depth`` float32 m, ``instance`` int32, ``thickness`` float32 m."""

    depth: np.ndarray
    instance: np.ndarray
    thickness: np.ndarray


def _rays(K: np.ndarray, width: int, height: int, world_from_camera: np.ndarray, crop: tuple):
    """(origin (3,), unit world directions (n, 3) of the crop's pixel centres row by row, world_from_camera[:3, :3])."""
    x0, y0, x1, y1 = crop
    dirs_cam = pixel_rays(K, width, height)[y0:y1, x0:x1].reshape(-1, 3)
    R, origin = world_from_camera[:3, :3], world_from_camera[:3, 3]
    dirs = dirs_cam @ R.T
    return origin, dirs / np.linalg.norm(dirs, axis=1, keepdims=True), R


def raycast(meshes_world: list[trimesh.Trimesh], K: np.ndarray, width: int, height: int,
            world_from_camera: np.ndarray, crop: tuple | None = None, thickness: bool = True) -> RaycastResult:
    """Ray-cast pixel centres of ``crop`` against world-frame meshes.

    Parameters
    ----------
    meshes_world : list of trimesh.Trimesh
        Closed meshes in the world frame, metres; mesh ``i`` gets instance id ``i + 1``.
    K : (3, 3) float64
        Intrinsics of the full ``width`` x ``height`` frame (pixels).
    world_from_camera : (4, 4) float64
        Rigid camera pose, OpenCV axes.
    crop : (x0, y0, x1, y1) ints or None
        Pixel-corner region (``x1``/``y1`` exclusive, as :func:`~xsection_toolkit.dataset_spec.camera.projected_box`
        returns); default the whole frame.
    thickness : bool
        False casts for first hits only (depth and instance; ``thickness`` stays 0), which is several times faster.
    """
    x0, y0, x1, y1 = crop or (0, 0, width, height)
    origin, unit, R = _rays(K, width, height, world_from_camera, (x0, y0, x1, y1))
    n = len(unit)
    hits_z, hits_back, hits_id, hits_ray = [], [], [], []
    for idx, mesh in enumerate(meshes_world):
        loc, ray, tri = mesh.ray.intersects_location(np.repeat(origin[None], n, 0), unit, multiple_hits=thickness)
        if len(ray) == 0:
            continue
        z = (loc - origin) @ R[:, 2]  # planar depth: projection on the optical axis
        back = np.einsum("ij,ij->i", mesh.face_normals[tri], unit[ray]) > 0
        hits_z.append(z)
        hits_back.append(back)
        hits_id.append(np.full(len(ray), idx + 1))
        hits_ray.append(ray)
    depth = np.zeros(n, np.float32)
    instance = np.zeros(n, np.int32)
    thickness = np.zeros(n, np.float32)
    if hits_z:
        z, back, ids, ray = (np.concatenate(a) for a in (hits_z, hits_back, hits_id, hits_ray))
        order = np.lexsort((z, ray))
        z, back, ids, ray = z[order], back[order], ids[order], ray[order]
        starts = np.flatnonzero(np.r_[True, ray[1:] != ray[:-1]])
        ends = np.r_[starts[1:], len(ray)]
        for s, e in zip(starts, ends):
            r = ray[s]
            if back[s]:
                continue  # first hit is a back face: camera inside or open mesh; no visible front surface
            depth[r], instance[r] = z[s], ids[s]
            later = np.flatnonzero(back[s + 1:e] & (z[s + 1:e] > z[s] + 1e-9))
            if len(later):
                thickness[r] = z[s + 1 + later[0]] - z[s]
    shape = (y1 - y0, x1 - x0)
    return RaycastResult(depth.reshape(shape), instance.reshape(shape), thickness.reshape(shape))


def raycast_intervals(meshes_world: list[trimesh.Trimesh], K: np.ndarray, width: int, height: int,
                      world_from_camera: np.ndarray, n_layers: int, crop: tuple | None = None) -> np.ndarray:
    """The first ``n_layers`` solid intervals along each pixel-centre ray of ``crop`` (every hit of every mesh).

    Along a ray sorted by distance, a front-facing hit raises the inside count and a back-facing hit lowers it
    (a back face met outside all matter is skipped); an interval runs from the hit that raises the count from 0
    to the hit that brings it back to 0, so overlapping objects form one interval (their union).

    Returns (h, w, n_layers, 2) float32: (z_entry, z_exit) in metres, planar z, zeros where the ray has fewer
    intervals. Parameters as :func:`raycast`.
    """
    x0, y0, x1, y1 = crop or (0, 0, width, height)
    origin, unit, R = _rays(K, width, height, world_from_camera, (x0, y0, x1, y1))
    n = len(unit)
    zs, backs, rays = [], [], []
    for mesh in meshes_world:
        loc, ray, tri = mesh.ray.intersects_location(np.repeat(origin[None], n, 0), unit, multiple_hits=True)
        zs.append((loc - origin) @ R[:, 2])
        backs.append(np.einsum("ij,ij->i", mesh.face_normals[tri], unit[ray]) > 0)
        rays.append(ray)
    out = np.zeros((n, n_layers, 2), np.float32)
    if rays:
        z, back, ray = (np.concatenate(a) for a in (zs, backs, rays))
        order = np.lexsort((z, ray))
        z, back, ray = z[order], back[order], ray[order]
        starts = np.flatnonzero(np.r_[True, ray[1:] != ray[:-1]]) if len(ray) else np.zeros(0, int)
        for s, e in zip(starts, np.r_[starts[1:], len(ray)]):
            inside, found, entry = 0, 0, 0.0
            for zi, bi in zip(z[s:e], back[s:e]):
                if not bi:
                    if inside == 0:
                        entry = zi
                    inside += 1
                elif inside > 0:
                    inside -= 1
                    if inside == 0:
                        out[ray[s], found] = entry, zi
                        found += 1
                        if found == n_layers:
                            break
    return out.reshape(y1 - y0, x1 - x0, n_layers, 2)
