"""The voxel grid of the fuser.

:class:`VoxelGrid`: axis-aligned in the world frame, cubic voxels of ``voxel_size`` metres. Voxel ``(i, j, k)`` is
the cube ``[origin + (i, j, k) * voxel_size, origin + (i + 1, j + 1, k + 1) * voxel_size)``; its value lives at
the cube's **centre** ``origin + (i + 0.5, j + 0.5, k + 0.5) * voxel_size`` (Open3D's ``UniformTSDFVolume`` uses
the same placement). Arrays are indexed ``[i, j, k]`` = ``[x, y, z]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["VoxelGrid", "MAX_VOXELS"]

MAX_VOXELS = 1 << 31  # flat indices stay well inside int64 and memory stays bounded


@dataclass(frozen=True, eq=False)
class VoxelGrid:
    """Axis-aligned grid of cubic voxels.

    - ``origin``: (3,) float64 metres, the grid's minimum corner (``bounds_min``).
    - ``voxel_size``: metres, the voxel edge.
    - ``shape``: ``(nx, ny, nz)`` voxels. Voxel centres are ``origin + (index + 0.5) * voxel_size``.
    """

    origin: np.ndarray
    voxel_size: float
    shape: tuple

    def __post_init__(self):
        origin = np.asarray(self.origin, dtype=np.float64).reshape(-1)
        if origin.shape != (3,) or not np.all(np.isfinite(origin)):
            raise ValueError(f"VoxelGrid.origin: expected 3 finite numbers, got {self.origin!r}")
        vs = float(self.voxel_size)
        if not (math.isfinite(vs) and vs > 0):
            raise ValueError(f"voxel_size: must be a finite number > 0, got {self.voxel_size!r}")
        shape = tuple(int(n) for n in self.shape)
        if len(shape) != 3 or min(shape) < 1:
            raise ValueError(f"VoxelGrid.shape: expected 3 positive integers, got {self.shape!r}")
        if math.prod(shape) > MAX_VOXELS:
            raise ValueError(f"VoxelGrid.shape: {shape} has more than {MAX_VOXELS} voxels")
        origin.setflags(write=False)
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "voxel_size", vs)
        object.__setattr__(self, "shape", shape)

    def __eq__(self, other) -> bool:
        if not isinstance(other, VoxelGrid):
            return NotImplemented
        same = self.shape == other.shape and self.voxel_size == other.voxel_size
        return same and np.array_equal(self.origin, other.origin)

    def __hash__(self) -> int:
        return hash((self.shape, self.voxel_size, tuple(self.origin.tolist())))

    @classmethod
    def from_bounds(cls, bounds_min, bounds_max, voxel_size) -> "VoxelGrid":
        """Grid starting at ``bounds_min`` covering ``bounds_max`` (metres, (3,) each).

        ``shape = ceil((bounds_max - bounds_min) / voxel_size)`` per axis, where a quotient within 1e-6 of an
        integer counts as that integer; the grid's true maximum corner is :attr:`bounds_max`.
        """
        bmin = np.asarray(bounds_min, dtype=np.float64).reshape(-1)
        bmax = np.asarray(bounds_max, dtype=np.float64).reshape(-1)
        if bmin.shape != (3,) or not np.all(np.isfinite(bmin)):
            raise ValueError(f"bounds_min: expected 3 finite numbers, got {bounds_min!r}")
        if bmax.shape != (3,) or not np.all(np.isfinite(bmax)):
            raise ValueError(f"bounds_max: expected 3 finite numbers, got {bounds_max!r}")
        if np.any(bmin >= bmax):
            raise ValueError(f"bounds_min must be < bounds_max on every axis, got {bmin.tolist()} and {bmax.tolist()}")
        vs = float(voxel_size)
        if not (math.isfinite(vs) and vs > 0):
            raise ValueError(f"voxel_size: must be a finite number > 0, got {voxel_size!r}")
        q = (bmax - bmin) / vs
        n = np.where(np.abs(q - np.round(q)) < 1e-6 * np.maximum(1.0, q), np.round(q), np.ceil(q))
        shape = tuple(int(max(1, v)) for v in n)
        if math.prod(shape) > MAX_VOXELS:
            raise ValueError(f"voxel_size (--voxel-size): {vs} m over these bounds gives {shape} voxels, more than "
                             f"{MAX_VOXELS}")
        return cls(bmin, vs, shape)

    @property
    def bounds_min(self) -> np.ndarray:
        """(3,) float64 minimum corner of the grid, metres."""
        return self.origin.copy()

    @property
    def bounds_max(self) -> np.ndarray:
        """(3,) float64 maximum corner of the grid, metres."""
        return self.origin + np.asarray(self.shape) * self.voxel_size

    def axis_centers(self, axis: int) -> np.ndarray:
        """(n_axis,) float64 world coordinates of the voxel centres along one axis (0 = x, 1 = y, 2 = z)."""
        return self.origin[axis] + (np.arange(self.shape[axis]) + 0.5) * self.voxel_size

    def centers(self) -> np.ndarray:
        """(nx, ny, nz, 3) float64 world coordinates of every voxel centre (memory: 24 bytes per voxel)."""
        return np.stack(np.meshgrid(*(self.axis_centers(a) for a in range(3)), indexing="ij"), axis=-1)

    def index_of(self, points) -> np.ndarray:
        """(N, 3) world points -> (N, 3) int64 indices of the voxels containing them (may lie outside the grid)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return np.floor((p - self.origin) / self.voxel_size).astype(np.int64)

    def contains(self, points) -> np.ndarray:
        """(N, 3) world points -> (N,) bool, inside ``[bounds_min, bounds_max)``."""
        q = (np.asarray(points, dtype=np.float64).reshape(-1, 3) - self.origin) / self.voxel_size
        ok = (q >= 0) & (q < np.asarray(self.shape))  # = 0 <= floor(q) < shape, without the floor
        return ok[:, 0] & ok[:, 1] & ok[:, 2]  # np.all(axis=1) on a narrow array is several times slower
