"""Pieces of the brute-force references of the fuser's per-voxel rules (tests/test_fusion*.py): float64, every
voxel, no culling."""

from __future__ import annotations

import numpy as np


def voxel_pixels(grid, K: np.ndarray, world_from_camera: np.ndarray, width: int, height: int):
    """Project every voxel centre of ``grid`` into a ``width`` x ``height`` image with intrinsics ``K``.

    Returns ``z`` (N,) float64 camera depth (m), ``ui``, ``vi`` (N,) int64 nearest pixel (0 where off the image),
    ``ok`` (N,) bool: in front of the camera and inside the image.
    """
    c = grid.centers().reshape(-1, 3)
    cam = np.linalg.inv(world_from_camera)
    p = c @ cam[:3, :3].T + cam[:3, 3]
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.floor(K[0, 0] * p[:, 0] / z + K[0, 2] + 0.5)
        v = np.floor(K[1, 1] * p[:, 1] / z + K[1, 2] + 0.5)
    ok = (z > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    return z, np.where(ok, u, 0).astype(int), np.where(ok, v, 0).astype(int), ok


def running_average(T: np.ndarray, Wt: np.ndarray, upd: np.ndarray, phi: np.ndarray, wn: float):
    """The weighted running average on the voxels ``upd`` (N,) bool: new (tsdf, weight) in the shape of ``T``."""
    Tf, Wf = T.reshape(-1), Wt.reshape(-1)
    return (np.where(upd, (Wf * Tf + wn * phi) / (Wf + wn), Tf).reshape(T.shape),
            np.where(upd, Wf + wn, Wf).reshape(T.shape))
