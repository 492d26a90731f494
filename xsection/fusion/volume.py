"""Thickness-enhanced TSDF fusion (the paper's "Enhanced TSDF Fusion") and the depth-only baseline ("DF").

Grid
    :class:`VoxelGrid`: axis-aligned in the world frame, cubic voxels of ``voxel_size`` metres. Voxel
    ``(i, j, k)`` is the cube ``[origin + (i, j, k) * voxel_size, origin + (i + 1, j + 1, k + 1) * voxel_size)``;
    its value lives at the cube's **centre** ``origin + (i + 0.5, j + 0.5, k + 0.5) * voxel_size`` (Open3D's
    ``UniformTSDFVolume`` uses the same placement). Arrays are indexed ``[i, j, k]`` = ``[x, y, z]``.

Per-frame update (one pixel ray, all quantities planar z in metres, ``tau`` = ``truncation``)
    A voxel centre ``p`` is moved into the camera frame, ``(x, y, z) = camera_from_world @ p``, and projected
    with ``u = fx x / z + cx``, ``v = fy y / z + cy``. It takes the **nearest pixel**: column
    ``floor(u + 0.5)``, row ``floor(v + 0.5)`` (the pixel whose square ``[u - .5, u + .5)`` contains the
    projection, the convention of :mod:`xsection.camera`); voxels with ``z <= 0`` or outside the image are not
    updated. With ``d`` the depth and ``t`` the thickness of that pixel:

    - **no measurement**: ``d == 0`` (or ``mask`` false) -> the voxel is not updated;
    - **DF pixel** (no thickness given, or ``t == 0`` there): ``phi = clip((d - z) / tau, -1, 1)`` for
      ``z <= d + tau``; voxels with ``z > d + tau`` are **not updated** (standard Curless-Levoy / KinectFusion);
    - **thickness pixel** (``t > 0``): ``phi = max(clip((d - z) / tau, -1, 1), clip((z - (d + t)) / tau, -1, 1))``
      for ``z <= d + t + tau``. For ``t >= 2 tau`` this is exactly the paper's equation: ``+1`` up to
      ``d - tau``, the front ramp ``(d - z) / tau``, ``-1`` on ``[d + tau, d + t - tau]``, the back ramp
      ``(z - (d + t)) / tau`` (the paper's ``(d + t - z) / -tau``) and ``+1`` at ``d + t + tau``.
      **Overlap case** ``t < 2 tau`` (the paper leaves it undefined): the two ramps cross, and the larger of the
      two wins, so the profile is a "V" with zero crossings exactly at the front surface ``d`` and the back
      surface ``d + t`` and its minimum ``-t / (2 tau)`` at the object's centre ``d + t / 2``.
    - **behind the object** (``z > d + t + tau``): the paper's ``phi`` is ``+1`` there, but by default such
      voxels are **not updated**, the thickness counterpart of DF's ``z > d + tau`` rule: thickness describes
      only the first object along the ray ("later surfaces are ignored by design"), so writing ``+1`` further
      back would carve occluded space (e.g. the table behind an object). ``carve_behind=True`` writes the
      literal ``+1`` for every ``z > d + t + tau`` in the frustum.

    Frames are fused by the weighted running average ``tsdf = (w tsdf + w_new phi) / (w + w_new)``,
    ``w += w_new`` on every updated voxel, kept as its two sums ``sum(w_new phi)`` and ``sum(w_new)`` (one update =
    two additions; ``tsdf`` = their ratio, formed when read). ``tsdf`` is normalised by ``tau`` (so in
    ``[-1, 1]``); a voxel that was never updated has weight 0, reads as **unknown** (neither free nor occupied) and
    shows ``tsdf = 1``. A voxel only ever seen as free space stays exactly 1 (the two sums stay equal).

Occupancy
    The paper: "we classify voxels as occupied if the TSDF values are less than the truncation value tau".
    In metric units the TSDF lies in ``[-tau, tau]``, so normalised by ``tau`` this is ``tsdf < 1``:
    ``rule="paper"`` = ``weight > 0 & tsdf < 1``, i.e. every observed voxel that is inside the object **or within
    one truncation band of a surface** (the front ramp counts, so the occupied set extends up to ``tau`` in front
    of each surface). ``rule="inside"`` = ``weight > 0 & tsdf < 0`` (the Voxlets convention, surface-accurate).
    Under "paper" the front bands of all views accumulate (a ``+1`` from another view averages a ramp value to
    something still below 1), so with more views the occupied set grows towards a full shell up to ``tau`` thick
    around each object and precision falls; "inside" has no such drift.

Speed
    The grid is split into blocks of 8^3 voxels. Per frame each block is classified from its 8 corners and
    min/max image pyramids of the per-pixel limits: outside the frustum or behind every update limit (skipped),
    entirely in front of every surface band (``phi = +1`` everywhere), entirely inside a thickness interior
    (``phi = -1``), or mixed. Uniform blocks are updated without projecting a single voxel; only mixed blocks
    (near surfaces, silhouettes, the frustum's sides and the camera plane) run the per-voxel projection. The
    classification is conservative, so the result is the per-voxel rule above on every voxel.

    Back ends (``device``): ``"numba"``, the CPU default, runs all of this as compiled loops
    (:mod:`xsection.fusion.kernels`, float64 projection) on worker threads. ``"numpy"`` (no compiler needed) and
    torch (``"cpu"``, ``"cuda"``) run it as array passes: superblocks of 4^3 blocks are classified first and mixed
    blocks are refined once into 4^3 sub-cells, and the per-voxel projection is in float32 (a voxel centre within
    ~1e-5 pixel of a pixel border may round to the neighbouring pixel). Every back end gives the same volume up to
    such border voxels and float32 rounding of the sums.
"""

from __future__ import annotations

import math
import os
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from xsection.camera import CameraError, check_intrinsics, check_pose
from xsection.fusion import kernels

__all__ = [
    "OCCUPANCY_RULES",
    "UNKNOWN",
    "FREE",
    "OCCUPIED",
    "VoxelGrid",
    "TSDFVolume",
    "IntegrationStats",
    "OutOfBoundsWarning",
    "camera_from_world",
]

OCCUPANCY_RULES = ("paper", "inside")
UNKNOWN, FREE, OCCUPIED = -1, 0, 1
FILE_FORMAT = "xsection-tsdf"
FILE_VERSION = 1

_BLOCK = kernels.BLOCK  # voxels per block edge; 8^3 = 512 keeps a block's arithmetic in cache
_B3 = _BLOCK**3
_SUB = 4  # mixed blocks are refined once into 4^3 sub-cells
_SUPER = 4  # blocks per superblock edge (frustum culling only)
_SUB_OFFSETS = np.array([[a, b, c] for a in (0, _SUB) for b in (0, _SUB) for c in (0, _SUB)], dtype=np.int64)
_NEAR = kernels.NEAR  # metres: blocks reaching this close to the camera plane take the guarded per-voxel path
_MAX_VOXELS = 1 << 31  # flat indices stay well inside int64 and memory stays bounded


class OutOfBoundsWarning(UserWarning):
    """A frame's measured surface lies (mostly) outside the volume: bounds that do not contain the object."""


def camera_from_world(world_from_camera) -> np.ndarray:
    """(4, 4) float64 inverse of a rigid ``world_from_camera`` (raises :class:`CameraError` if not rigid)."""
    T = check_pose(world_from_camera, "world_from_camera")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-5 or np.linalg.det(R) < 0:
        raise CameraError("world_from_camera: rotation block is not a proper rotation (a camera pose must be rigid)")
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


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
        if math.prod(shape) > _MAX_VOXELS:
            raise ValueError(f"VoxelGrid.shape: {shape} has more than {_MAX_VOXELS} voxels")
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
        if math.prod(shape) > _MAX_VOXELS:
            raise ValueError(f"voxel_size: {vs} m over these bounds gives {shape} voxels, more than {_MAX_VOXELS}")
        return cls(bmin, vs, shape)

    @property
    def bounds_min(self) -> np.ndarray:
        return self.origin.copy()

    @property
    def bounds_max(self) -> np.ndarray:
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


@dataclass
class IntegrationStats:
    """What one :meth:`TSDFVolume.integrate` call did.

    - ``voxels_updated``: voxels whose weight grew.
    - ``blocks_uniform`` / ``blocks_mixed``: 8^3 blocks updated as slabs / projected voxel by voxel.
    - ``fraction_outside``: share of the frame's measured surface points (a pixel grid subsample) outside the grid.
    - ``seconds``: wall time of the call.
    """

    voxels_updated: int
    blocks_uniform: int
    blocks_mixed: int
    fraction_outside: float
    seconds: float


# ----------------------------------------------------------------------------------------------------------------
# Back ends: the compiled block kernel (numba, :mod:`xsection.fusion.kernels`) on the CPU, and the same culling as
# array passes on NumPy or on torch (CPU threads or CUDA)


class _NumpyOps:
    name = "numpy"
    index_dtype = np.intp

    def asarray(self, a, dtype=None):
        return np.ascontiguousarray(a, dtype=dtype)

    def to_numpy(self, a):
        return a

    def full(self, shape, value):
        return np.full(shape, value, dtype=np.float32)

    take = staticmethod(np.take)

    @staticmethod
    def put(a, idx, v):
        a[idx] = v

    @staticmethod
    def clip_(a, lo, hi):  # np.clip's wrapper costs more than the two ufuncs (same values, NaN included)
        np.maximum(a, lo, out=a)
        return np.minimum(a, hi, out=a)

    @staticmethod
    def maximum_(a, b):
        return np.maximum(a, b, out=a)

    @staticmethod
    def to_index(a):
        return a.astype(np.intp)

    nonzero = staticmethod(np.flatnonzero)

    @staticmethod
    def where(c, a, b):
        return np.where(c, a, b)

    @staticmethod
    def count(mask_or_idx):
        return int(mask_or_idx.size)


class _NumbaOps(_NumpyOps):
    """NumPy storage, updated by the compiled kernel instead of the array passes."""

    name = "numba"


class _TorchOps:
    def __init__(self, device):
        import torch

        self.torch = torch
        self.device = torch.device(device)
        self.name = f"torch:{self.device}"
        self.index_dtype = torch.int64

    def asarray(self, a, dtype=None):
        t = self.torch
        if isinstance(a, np.ndarray):
            a = np.ascontiguousarray(a, dtype=dtype)
            return t.from_numpy(a).to(self.device)
        return t.as_tensor(a, device=self.device)

    def to_numpy(self, a):
        return a.numpy() if a.device.type == "cpu" else a.cpu().numpy()

    def full(self, shape, value):
        return self.torch.full(shape, value, dtype=self.torch.float32, device=self.device)

    def take(self, a, idx):
        return self.torch.take(a, idx)

    @staticmethod
    def put(a, idx, v):
        a[idx] = v

    @staticmethod
    def clip_(a, lo, hi):
        return a.clamp_(lo, hi)

    def maximum_(self, a, b):
        return self.torch.maximum(a, b, out=a)

    def to_index(self, a):
        return a.to(self.torch.int64)

    @staticmethod
    def nonzero(mask):
        return mask.reshape(-1).nonzero().reshape(-1)

    def where(self, c, a, b):
        return self.torch.where(c, a, b)

    @staticmethod
    def count(mask_or_idx):
        return int(mask_or_idx.numel())


_POOLS: dict = {}


def _default_threads() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _pool(n: int):
    """One shared pool per thread count: volumes are cheap to create, threads are not."""
    from concurrent.futures import ThreadPoolExecutor

    if n not in _POOLS:
        _POOLS[n] = ThreadPoolExecutor(max_workers=n, thread_name_prefix="xsection-fusion")
    return _POOLS[n]


def _make_ops(device: str):
    """``device``: "auto" (CUDA through torch when available, else the compiled kernel, else NumPy), "numba",
    "numpy", "cpu" (torch CPU threads), "cuda" / "cuda:N" (torch)."""
    if device == "numpy":
        return _NumpyOps()
    if device == "numba":
        if not kernels.available():
            raise ValueError("device='numba' needs numba, which is not installed (use device='numpy')")
        return _NumbaOps()
    if device == "auto":
        import importlib.util

        if importlib.util.find_spec("torch") is not None:
            import torch

            if torch.cuda.is_available():
                return _TorchOps("cuda")
        return _NumbaOps() if kernels.available() else _NumpyOps()
    if device == "cpu" or device.startswith("cuda"):
        try:
            import torch
        except ImportError as e:
            raise ValueError(f"device={device!r} needs torch, which is not installed (use device='numpy')") from e
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise ValueError(f"device={device!r}: CUDA is not available")
        return _TorchOps(device)
    raise ValueError(f"device: expected 'auto', 'numba', 'numpy', 'cpu' or 'cuda[:N]', got {device!r}")


# ----------------------------------------------------------------------------------------------------------------
# Per-frame pixel tables


def _reduce4(a: np.ndarray, ufunc, fill) -> np.ndarray:
    """(H, W) -> (ceil(H / 4), ceil(W / 4)): ``ufunc`` over each 4x4 tile, the image padded with ``fill`` (the
    same values as two 2x2 pyramid steps)."""
    h, w = a.shape
    if h % 4 or w % 4:
        a = np.pad(a, ((0, -h % 4), (0, -w % 4)), constant_values=fill)
    t = ufunc(a[0::4], a[1::4])
    ufunc(t, a[2::4], out=t)
    ufunc(t, a[3::4], out=t)
    c = ufunc(t[:, 0::4], t[:, 1::4])
    ufunc(c, t[:, 2::4], out=c)
    ufunc(c, t[:, 3::4], out=c)
    return c


class _Pyramid:
    """Min or max mip pyramids of a stack of (H, W) images; ``query`` bounds rectangles from at most four tiles.

    Levels below ``first`` (tiles under 2^first pixels) are not kept: a small rectangle is bounded by coarser
    tiles, a superset, which only makes the classification more conservative. ``level2``: the images are already
    reduced to level 2 (4x4 tiles, e.g. by :func:`_reduce4`).
    """

    def __init__(self, imgs: np.ndarray, op: str, first: int = 2, level2: bool = False):
        reduce = np.minimum if op == "min" else np.maximum
        fill = np.inf if op == "min" else -np.inf
        a = imgs
        levels = []
        level = 2 if level2 else 0
        while True:
            if level >= first:
                levels.append(a)
            if max(a.shape[1:]) <= 1:
                if not levels:  # an image smaller than one tile of level `first`
                    levels.append(a)
                    first = level
                break
            h, w = a.shape[1:]
            if h % 2 or w % 2:
                b = np.empty((a.shape[0], h + h % 2, w + w % 2), a.dtype)
                b[:, :h, :w] = a
                b[:, h:] = fill
                b[:, :, w:] = fill
                a = b
            a = reduce(a[:, 0::2], a[:, 1::2])  # row pairs first: contiguous rows, half the data for the columns
            a = reduce(a[:, :, 0::2], a[:, :, 1::2])
            level += 1
        self.reduce = reduce
        self.first = first
        self.flat = np.concatenate([lv.reshape(len(imgs), -1) for lv in levels], axis=1)
        self.offsets = np.cumsum([0] + [lv[0].size for lv in levels[:-1]])
        self.widths = np.array([lv.shape[2] for lv in levels])
        self.top = self.first + len(levels) - 1

    def tiles(self, u0, u1, v0, v1):
        """Flat indices (4 arrays) of the tiles that :meth:`query` reduces over; pyramids of images of one size
        share them."""
        span = np.maximum(u1 - u0, v1 - v0)
        # ceil(log2(span + 1)) = bit length of span (frexp's exponent; 0 for span 0), exact for integers
        k = np.frexp(span)[1].astype(np.int64)
        np.clip(k, self.first, self.top, out=k)
        off, wid = self.offsets[k - self.first], self.widths[k - self.first]
        row0, row1 = off + (v0 >> k) * wid, off + (v1 >> k) * wid
        tx0, tx1 = u0 >> k, u1 >> k
        return row0 + tx0, row0 + tx1, row1 + tx0, row1 + tx1

    def reduce_tiles(self, tiles) -> np.ndarray:
        f, r = self.flat, self.reduce
        a, b, c, d = tiles
        # np.take along axis 1, not f[:, idx]: the same gather, several times faster in NumPy 1.x
        out = r(np.take(f, a, axis=1), np.take(f, b, axis=1))
        r(out, np.take(f, c, axis=1), out=out)
        r(out, np.take(f, d, axis=1), out=out)
        return out

    def same_tiles(self, other: "_Pyramid") -> bool:
        return (self.first == other.first and self.top == other.top and np.array_equal(self.offsets, other.offsets)
                and np.array_equal(self.widths, other.widths))

    def query(self, u0, u1, v0, v1) -> np.ndarray:
        """(C, n) reduction over each inclusive pixel rectangle ``[u0, u1] x [v0, v1]`` (inside the image), or over
        a superset of it: a span of at most ``2**k`` pixels touches at most two tiles of level ``k`` per axis."""
        return self.reduce_tiles(self.tiles(u0, u1, v0, v1))


class _PixelTables:
    """Per-pixel update limits of one frame.

    ``D`` (depth), ``Zl`` (the farthest z a pixel updates, -inf = none) and ``Bk`` (back surface ``d + t``, +inf
    where there is no thickness) are padded by one invalid pixel on every side for the voxel kernel; the pyramids
    bound them over pixel rectangles for the block classification.
    """

    def __init__(self, depth, thickness, valid, tau, carve_behind, buffers=None):
        inf = np.float32(np.inf)
        tau = np.float32(tau)
        H, W = depth.shape
        everywhere = bool(valid.all())
        tpix = None
        if thickness is not None:
            tpix = thickness > 0
            if not everywhere:
                tpix &= valid
        self.has_thickness = bool(tpix is not None and tpix.any())
        self.carve_behind = carve_behind
        # Padded tables: only the border is filled, the interior is written once. D keeps the raw depth on
        # invalid pixels too: the kernel never reads it there (Zl = -inf).
        # ``buffers`` (a dict the volume keeps) recycles the padded tables across frames of one size: fresh
        # megabyte arrays cost page faults on first touch.
        buf = {} if buffers is None else buffers
        self.D = _padded(H, W, 0.0, buf, "D")
        self.D[1:-1, 1:-1] = depth
        # zl and bk are built contiguous (the padded tables' strided interiors are slower to compute in) and
        # copied in once.
        self.Zl = _padded(H, W, -inf, buf, "Zl")
        self.Bk = None
        bk = None
        if self.has_thickness:
            bk = np.add(depth, thickness)  # back surface d + t (= d where t == 0)
            zl = np.add(bk, tau)  # d + t + tau on thickness pixels, d + tau on DF pixels
            if carve_behind:
                np.copyto(zl, inf, where=tpix)
            np.copyto(bk, inf, where=~tpix)
            self.Bk = _padded(H, W, inf, buf, "Bk")
            self.Bk[1:-1, 1:-1] = bk
        else:
            zl = np.add(depth, tau)
        if not everywhere:
            np.copyto(zl, -inf, where=~valid)
        self.Zl[1:-1, 1:-1] = zl
        self.zl_top = float(zl.max())
        # Pyramid inputs: -inf depth fails every uniform test of a rectangle holding an invalid pixel. Rows:
        # mins = (d[, back - tau]), maxs = (Zl[, d[, back + tau]]) with d = -inf on invalid pixels and
        # back -+ tau = -+inf off thickness pixels.
        if max(H, W) <= 2:  # tiny images: the pyramid has no level 2
            mins = [np.where(valid, depth, -inf)]
            maxs = [zl]
            if self.has_thickness:
                maxs.append(mins[0])
                mins.append(np.where(tpix, bk - tau, -inf))
                if carve_behind:
                    maxs.append(bk + tau)
            self.min = _Pyramid(np.stack(mins), "min")
            self.max = _Pyramid(np.stack(maxs), "max")
            self.shared_tiles = self.min.same_tiles(self.max)
            return
        # Level 2 (4x4 tiles) straight from the images: valid depths are > 0, so a tile whose depth minimum is 0
        # holds an invalid pixel, and one whose maximum is 0 holds no valid one; the back-surface table is +inf
        # exactly off thickness pixels, and min / max commute with adding a constant.
        dv = depth if everywhere else depth * valid
        dmin = _reduce4(dv, np.minimum, inf)
        dmin[dmin == 0] = -inf
        mins = [dmin]
        maxs = [_reduce4(zl, np.maximum, -inf)]
        if self.has_thickness:
            dmax = _reduce4(dv, np.maximum, -inf)
            dmax[dmax == 0] = -inf
            maxs.append(dmax)
            bmax = _reduce4(bk, np.maximum, -inf)
            all_t = np.isfinite(bmax)
            mins.append(np.where(all_t, _reduce4(bk, np.minimum, inf) - tau, -inf))
            if carve_behind:
                maxs.append(np.where(all_t, bmax + tau, inf))
        self.min = _Pyramid(np.stack(mins), "min", level2=True)
        self.max = _Pyramid(np.stack(maxs), "max", level2=True)
        self.shared_tiles = self.min.same_tiles(self.max)


def _padded(H, W, border, buffers: dict, name: str) -> np.ndarray:
    """(H + 2, W + 2) float32 with ``border`` on its one-pixel frame and an unspecified interior, taken from
    ``buffers[name]`` when that has this shape."""
    a = buffers.get(name)
    if a is None or a.shape != (H + 2, W + 2):
        a = buffers[name] = np.empty((H + 2, W + 2), np.float32)
    a[0] = a[-1] = border
    a[:, 0] = a[:, -1] = border
    return a


@dataclass
class _FrameGeometry:
    """Camera-frame placement of the grid for one frame (float64)."""

    c0: np.ndarray  # (3,) camera coordinates of voxel (0, 0, 0)'s centre
    steps: np.ndarray  # (3, 3) column a = camera-frame displacement of one voxel along world axis a
    planes: np.ndarray  # (4, 3) inward unit normals of the frustum's side planes (through the camera centre)
    K: np.ndarray
    W: int
    H: int


class _CellShape:
    """Index tables of an S^3 cell in the padded storage (S a power of two)."""

    def __init__(self, S, padded, ops):
        px, py, pz = padded
        li, lj, lk = (a.ravel() for a in np.indices((S, S, S)))
        self.ijk = np.stack([li, lj, lk], axis=1).astype(np.float64)
        self.strides = np.array([py * pz, pz, 1], dtype=np.int64)
        self.local_flat = ops.asarray((li * (py * pz) + lj * pz + lk).astype(np.int64))
        self.local_ijk = [ops.asarray(a.astype(np.int64)) for a in (li, lj, lk)]
        self._ops = ops

    def local_projected(self, M):
        """``M @ offset`` for the offset of each voxel centre from the cell's first one, with ``M`` (3, 3) the
        per-voxel-index step matrix (e.g. ``P @ steps``): three (S^3,) float32 arrays."""
        c = (self.ijk @ M.T).astype(np.float32)
        return tuple(self._ops.asarray(np.ascontiguousarray(c[:, a])) for a in range(3))


# ----------------------------------------------------------------------------------------------------------------


class TSDFVolume:
    """Dense TSDF volume with the paper's thickness update (see the module docstring for the exact rules).

    Parameters
    ----------
    bounds_min, bounds_max : (3,) metres, world frame; the grid starts at ``bounds_min`` (see
        :meth:`VoxelGrid.from_bounds` for how the shape is rounded).
    voxel_size : metres.
    truncation : ``tau`` in metres (> 0); a few voxels is typical (the Voxlets data: 25 mm at 5 mm voxels).
    carve_behind : also write ``phi = +1`` behind ``d + t + tau`` on thickness pixels (the literal paper reading).
    device : "auto" (default: CUDA through torch when available, else "numba"), "numba" (the compiled CPU
        kernel of :mod:`xsection.fusion.kernels`), "numpy" (block-culled array passes, no compiler needed),
        "cpu" (the array kernel on torch CPU threads), "cuda" / "cuda:N" (torch).
    threads : worker threads of the "numba" and "numpy" back ends. ``None`` (default): one per CPU this process
        may use for "numba", 1 for "numpy" (its chunks overlap little: on the 2-CPU development machine they
        measured no gain). Threads work on disjoint voxels, so the volume is the same for any count.
    warn_outside : share (0-1) of a frame's measured surface points outside the bounds above which
        :meth:`integrate` warns :class:`OutOfBoundsWarning`. The default 0.9 flags frames that hardly touch the
        volume (bounds that miss the scene) without nagging about background beyond a tabletop grid; for
        object-only (masked) fusion a small value such as 0.02 catches bounds that clip the object.

    Attributes
    ----------
    tsdf : (nx, ny, nz) float32, read-only: the normalised TSDF in [-1, 1], i.e. the weighted mean of ``phi``
        over the frames (1 where never observed). Formed from the stored sums on first read after an update.
    weight : (nx, ny, nz) float32, read-only: accumulated weight (0 = unknown).
    grid : :class:`VoxelGrid`.
    """

    def __init__(self, bounds_min, bounds_max, voxel_size, truncation, *, carve_behind=False, device="auto",
                 warn_outside=0.9, threads=None):
        self.grid = VoxelGrid.from_bounds(bounds_min, bounds_max, voxel_size)
        tau = float(truncation)
        if not (math.isfinite(tau) and tau > 0):
            raise ValueError(f"truncation: must be a finite number > 0 (metres), got {truncation!r}")
        if tau < self.grid.voxel_size:
            warnings.warn(
                f"truncation {tau} m is below one voxel ({self.grid.voxel_size} m): the ramps fall between voxel "
                "centres and surfaces may alias",
                stacklevel=2,
            )
        self.truncation = tau
        self.carve_behind = bool(carve_behind)
        self.warn_outside = float(warn_outside)
        self.device = device
        self._ops = _make_ops(device)
        # The numba and NumPy kernels are single-threaded and release the GIL; independent chunks run on a small
        # shared thread pool. torch has its own.
        if threads is None:
            threads = _default_threads() if self._ops.name == "numba" else 1
        if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
            raise ValueError(f"threads: must be an integer >= 1 or None, got {threads!r}")
        self._threads = int(threads)
        host = self._ops.name in ("numpy", "numba")
        self._pool = _pool(self._threads) if host and self._threads > 1 else None
        # On a GPU kernel launches dominate, so every live block runs through the per-voxel kernel instead of
        # slab updates and sub-cell refinement (same values; the tests flip this on the CPU to check that).
        self._kernel_everything = self._ops.name.startswith("torch:cuda")
        self._nb = tuple(-(-n // _BLOCK) for n in self.grid.shape)
        self._padded = tuple(b * _BLOCK for b in self._nb)
        self.frames_integrated = 0
        self._table_buffers = {}  # per-frame pixel tables, recycled (integrate is not reentrant)
        self._alloc()
        self._init_block_tables()

    @classmethod
    def from_grid(cls, grid: VoxelGrid, truncation, **kwargs) -> "TSDFVolume":
        """A volume on exactly ``grid`` (same origin, voxel size and shape)."""
        vol = cls(grid.origin, grid.bounds_max, grid.voxel_size, truncation, **kwargs)
        if vol.grid.shape != grid.shape:  # cannot happen with integral bounds, but never fuse onto a shifted grid
            raise ValueError(f"grid: shape {grid.shape} did not round-trip (got {vol.grid.shape})")
        return vol

    # --- storage ------------------------------------------------------------------------------------------------

    def _alloc(self):
        # Storage is padded to whole blocks so that flat voxel indices need no bounds arithmetic; the padding is
        # never updated and never exposed. The running average is kept as its two sums, sum(w * phi) and sum(w),
        # so that an update is two additions; tsdf = sum / weight is formed when read.
        self._S = self._ops.full(self._padded, 0.0)
        self._W = self._ops.full(self._padded, 0.0)
        self._invalidate()

    def _invalidate(self):
        self._tsdf_cache = None
        self._host_cache = None

    def reset(self) -> None:
        """Forget every frame (all voxels unknown again)."""
        self._alloc()
        self.frames_integrated = 0

    def _init_block_tables(self):
        B = _BLOCK
        self._bijk = np.stack([a.ravel() for a in np.indices(self._nb)], axis=1).astype(np.int64)
        self._cells = {S: _CellShape(S, self._padded, self._ops) for S in (_BLOCK, _SUB)}
        nx, ny, nz = self.grid.shape
        self._partial = np.any((self._bijk + 1) * B > np.array(self.grid.shape), axis=1)
        # Superblocks of 4^3 blocks cull most of a large grid with a few hundred frustum tests.
        nsb = tuple(-(-n // _SUPER) for n in self._nb)
        self._sbijk = np.stack([a.ravel() for a in np.indices(nsb)], axis=1).astype(np.int64)
        self._sb_of_block = np.ravel_multi_index(tuple((self._bijk // _SUPER).T), nsb)

    def _view(self, name):
        """Read-only (nx, ny, nz) host view of a storage array (a host copy, made once per update, on CUDA)."""
        nx, ny, nz = self.grid.shape
        if self._host_cache is None:
            self._host_cache = {}
        if name not in self._host_cache:
            a = self._ops.to_numpy(getattr(self, name))[:nx, :ny, :nz]
            a.flags.writeable = False  # writes would silently desynchronise the two sums
            self._host_cache[name] = a
        return self._host_cache[name]

    @property
    def tsdf(self) -> np.ndarray:
        if self._tsdf_cache is None:
            w = self.weight
            t = np.ones(w.shape, np.float32)
            np.divide(self._view("_S"), w, out=t, where=w > 0)
            t.flags.writeable = False
            self._tsdf_cache = t
        return self._tsdf_cache

    @property
    def weight(self) -> np.ndarray:
        return self._view("_W")

    @property
    def shape(self) -> tuple:
        return self.grid.shape

    @property
    def voxel_size(self) -> float:
        return self.grid.voxel_size

    @property
    def bounds_min(self) -> np.ndarray:
        return self.grid.bounds_min

    @property
    def bounds_max(self) -> np.ndarray:
        return self.grid.bounds_max

    # --- queries ------------------------------------------------------------------------------------------------

    def observed(self) -> np.ndarray:
        """(nx, ny, nz) bool: voxels updated by at least one frame (weight > 0)."""
        return self.weight > 0

    def occupancy(self, rule: str = "paper") -> np.ndarray:
        """(nx, ny, nz) bool, True = occupied; False covers both free and unknown (see :meth:`classify`).

        ``rule="paper"``: ``weight > 0 & tsdf < 1`` (TSDF below the truncation value ``tau``, normalised);
        ``rule="inside"``: ``weight > 0 & tsdf < 0``.
        """
        if rule == "paper":
            return (self.weight > 0) & (self.tsdf < 1.0)
        if rule == "inside":
            return (self.weight > 0) & (self.tsdf < 0.0)
        raise ValueError(f"rule: expected one of {OCCUPANCY_RULES}, got {rule!r}")

    def classify(self, rule: str = "paper") -> np.ndarray:
        """(nx, ny, nz) int8: ``UNKNOWN`` (-1, weight 0), ``FREE`` (0) or ``OCCUPIED`` (1) under ``rule``."""
        out = np.where(self.occupancy(rule), np.int8(OCCUPIED), np.int8(FREE))
        out[~self.observed()] = UNKNOWN
        return out

    def extract_mesh(self, level: float = 0.0):
        """The ``tsdf == level`` surface as a ``trimesh.Trimesh`` in world coordinates (metres).

        Naive Surface Nets (Gibson 1998): one vertex per 2x2x2 cell of voxel centres that changes sign, at the
        mean of its edge crossings (linear interpolation), and one quad (two triangles) per sign-changing voxel
        edge. Only cells whose 8 voxels are all observed take part, so unknown space never makes a surface.
        Faces wind counter-clockwise seen from outside (normals point from ``tsdf < level`` towards
        ``tsdf > level``). Export with ``mesh.export("out.ply")`` or ``"out.obj"``.
        """
        from xsection.fusion.mesh import surface_nets

        import trimesh

        verts, faces = surface_nets(self.tsdf, self.observed(), float(level))
        verts = self.grid.origin + (verts + 0.5) * self.grid.voxel_size
        mesh = trimesh.Trimesh(vertices=verts, faces=faces, process=False)
        mesh.remove_unreferenced_vertices()  # cells on the edge of the observed region that no quad closes
        return mesh

    # --- integration --------------------------------------------------------------------------------------------

    def integrate(self, depth_m, K, world_from_camera, thickness_m=None, mask=None, weight=1.0) -> IntegrationStats:
        """Fuse one frame.

        Parameters
        ----------
        depth_m : (H, W) float, planar depth in metres; 0 = no measurement (skipped). NaN, infinite or negative
            values are an error.
        K : (3, 3) intrinsics, pixels, pixel centres at integer coordinates.
        world_from_camera : (4, 4) rigid pose, OpenCV camera axes.
        thickness_m : optional (H, W) float metres (``z_exit - z_entry``); 0 where there is none (DF update there).
        mask : optional (H, W) bool; only pixels where it is true contribute (e.g. object-only fusion).
        weight : weight ``w_new`` of this frame (> 0).

        Returns :class:`IntegrationStats`. Warns :class:`OutOfBoundsWarning` when more than ``warn_outside`` of
        the frame's measured points (a pixel grid subsample of the valid, masked depth) fall outside the grid.
        """
        t0 = time.perf_counter()
        depth, thick, mask, valid = self._check_frame(depth_m, thickness_m, mask)
        H, W = depth.shape
        K = np.asarray(K, dtype=np.float64)
        check_intrinsics(K, W, H, where="K")
        cam_T_world = camera_from_world(world_from_camera)
        wn = float(weight)
        if not (math.isfinite(wn) and wn > 0):
            raise ValueError(f"weight: must be a finite number > 0, got {weight!r}")

        frac = self._fraction_outside(depth, valid, K, world_from_camera)
        if frac > self.warn_outside:
            warnings.warn(
                f"{frac:.0%} of the frame's measured surface points lie outside the volume bounds "
                f"[{self.bounds_min.tolist()}, {self.bounds_max.tolist()}]: the bounds do not contain the scene",
                OutOfBoundsWarning,
                stacklevel=2,
            )
        stats = IntegrationStats(0, 0, 0, frac, 0.0)
        if valid.any():
            if self._ops.name == "numba":
                self._fuse_compiled(depth, thick, mask, K, cam_T_world, wn, stats)
            else:
                tables = _PixelTables(depth, thick, valid, self.truncation, self.carve_behind, self._table_buffers)
                self._fuse(tables, K, W, H, cam_T_world, wn, stats)
            self.frames_integrated += 1
            self._invalidate()
        stats.seconds = time.perf_counter() - t0
        return stats

    def _check_frame(self, depth_m, thickness_m, mask):
        depth = np.asarray(depth_m)
        if depth.ndim != 2:
            raise ValueError(f"depth_m: expected an (H, W) image, got shape {depth.shape}")
        depth = depth.astype(np.float32, copy=False)
        ok = _finite_nonnegative(depth)  # fast path; the exact checks below only name what is wrong
        if not ok and not np.all(np.isfinite(depth)):
            raise ValueError(
                f"depth_m: {int(np.count_nonzero(~np.isfinite(depth)))} NaN or infinite values "
                "(use 0 for 'no measurement')"
            )
        if not ok and np.any(depth < 0):
            raise ValueError(f"depth_m: {int(np.count_nonzero(depth < 0))} negative values (depth is planar z >= 0)")
        valid = depth > 0
        thick = None
        if thickness_m is not None:
            thick = np.asarray(thickness_m)
            if thick.shape != depth.shape:
                raise ValueError(f"thickness_m: shape {thick.shape} does not match depth_m {depth.shape}")
            thick = thick.astype(np.float32, copy=False)
            ok = _finite_nonnegative(thick)
            if not ok and not np.all(np.isfinite(thick)):
                raise ValueError(f"thickness_m: {int(np.count_nonzero(~np.isfinite(thick)))} NaN or infinite values")
            if not ok and np.any(thick < 0):
                raise ValueError(f"thickness_m: {int(np.count_nonzero(thick < 0))} negative values")
        m = None
        if mask is not None:
            m = np.asarray(mask)
            if m.shape != depth.shape:
                raise ValueError(f"mask: shape {m.shape} does not match depth_m {depth.shape}")
            if m.dtype != bool:
                if not np.issubdtype(m.dtype, np.integer):
                    raise ValueError(f"mask: expected a bool (or integer 0/1) image, got dtype {m.dtype}")
                m = m != 0
            valid &= m
        return depth, thick, m, valid

    def _fraction_outside(self, depth, valid, K, world_from_camera) -> float:
        H, W = depth.shape
        step = max(1, int(math.sqrt(H * W / 1024)))  # about a thousand samples whatever the resolution
        v, u = np.nonzero(valid[::step, ::step])
        if v.size == 0:
            return 0.0
        v, u = v * step, u * step
        z = depth[v, u].astype(np.float64)
        pc = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
        T = np.asarray(world_from_camera, dtype=np.float64)
        pw = pc @ T[:3, :3].T + T[:3, 3]
        return float(1.0 - self.grid.contains(pw).mean())

    def _fuse_compiled(self, depth, thick, mask, K, cam_T_world, wn, stats: IntegrationStats):
        """The numba kernels (:mod:`xsection.fusion.kernels`): the frame's pixel pyramid, then the blocks, each
        shared out over the worker threads."""
        H, W = depth.shape
        g = self._geometry(K, W, H, cam_T_world)
        c0, steps = np.ascontiguousarray(g.c0), np.ascontiguousarray(g.steps)
        depth = np.ascontiguousarray(depth)
        thick = np.zeros((0, 0), np.float32) if thick is None else np.ascontiguousarray(thick)
        mask = np.zeros((0, 0), bool) if mask is None else np.ascontiguousarray(mask)
        tau = self.truncation
        offsets, widths, heights = kernels.pyramid_shape(H, W)
        n_tiles = int(offsets[-1] + heights[-1] * widths[-1])
        table = self._table_buffers.get("pyramid")
        if table is None or len(table) != n_tiles:
            table = self._table_buffers["pyramid"] = np.empty((n_tiles, kernels.CHANNELS))
        self._split(kernels.pyramid_tiles, int(heights[0]),
                    (depth, thick, mask, tau, self.carve_behind), lead=(table, int(widths[0])))
        z_top = kernels.pyramid_levels(table, offsets, widths, heights)
        shape = np.array(self.grid.shape, dtype=np.int64)
        counts = self._split(kernels.fuse_blocks, self._nb[0],
                             (shape, c0, steps, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), depth,
                              thick, mask, tau, wn, self.carve_behind, table, offsets, widths, z_top),
                             lead=(self._S, self._W))
        voxels, uniform, mixed = np.sum(counts, axis=0).tolist()
        stats.voxels_updated += voxels
        stats.blocks_uniform += uniform
        stats.blocks_mixed += mixed

    def _split(self, kernel, n, args, lead=()):
        """``kernel(*lead, start, n, step, *args)`` for ``start`` in ``range(step)``: interleaved rows of ``range(n)``
        (so that uneven work, e.g. a frustum, spreads evenly), one share per worker thread; returns the list of
        results."""
        step = 1 if self._pool is None else max(1, min(n, self._threads))
        return self._run(kernel, [lead + (s, n, step) + args for s in range(step)])

    def _run(self, fn, tasks) -> list:
        """``[fn(*task) for task in tasks]``, on the worker threads when there are several (the kernels release the
        GIL, so independent tasks overlap); the calling thread runs the last task instead of waiting idle."""
        if self._pool is None or len(tasks) < 2:
            return [fn(*t) for t in tasks]
        futures = [self._pool.submit(fn, *t) for t in tasks[:-1]]
        last = fn(*tasks[-1])
        return [f.result() for f in futures] + [last]

    def _geometry(self, K, W, H, cam_T_world) -> _FrameGeometry:
        R, t = cam_T_world[:3, :3], cam_T_world[:3, 3]
        vs = self.grid.voxel_size
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        # Voxels round onto pixels for u in [-0.5, W - 0.5); one more pixel of margin on each side.
        u_lo, u_hi, v_lo, v_hi = -1.5, W + 0.5, -1.5, H + 0.5
        planes = np.array([[fx, 0, cx - u_lo], [-fx, 0, u_hi - cx], [0, fy, cy - v_lo], [0, -fy, v_hi - cy]], float)
        planes /= np.linalg.norm(planes, axis=1, keepdims=True)
        return _FrameGeometry(R @ (self.grid.origin + 0.5 * vs) + t, R * vs, planes, K, W, H)

    def _classify(self, ijk: np.ndarray, S: int, tables: _PixelTables, g: _FrameGeometry):
        """Label cells of S^3 voxels starting at voxel indices ``ijk`` (n, 3): 0 skip, 1 ``phi = +1`` on every
        voxel, 2 ``phi = -1`` on every voxel, 3 mixed. Also returns the camera coordinates (n, 3) of each cell's
        first voxel centre, whether the cell reaches the camera plane (``near``) and whether all its voxels project
        inside the image (``in_image``)."""
        n = len(ijk)
        oc = g.c0 + ijk @ g.steps.T
        ext = (S - 1) * g.steps
        zmin = oc[:, 2] + np.minimum(ext[2], 0).sum()
        zmax = oc[:, 2] + np.maximum(ext[2], 0).sum()
        centre = oc + 0.5 * ext.sum(axis=1)
        radius = 0.5 * (S - 1) * self.grid.voxel_size * math.sqrt(3) * (1 + 1e-9) + 1e-9
        alive = (zmax > 0) & (zmin <= tables.zl_top)
        alive &= np.all(g.planes @ centre.T >= -radius, axis=0)  # bounding sphere against the frustum sides
        near = alive & (zmin <= _NEAR)
        label = np.zeros(n, dtype=np.int8)
        label[near] = 3
        in_image = np.zeros(n, dtype=bool)
        cand = np.flatnonzero(alive & ~near)
        if cand.size == 0:
            return label, oc, near, in_image
        # Corners in premultiplied image coordinates (X, Y, z) = K @ p_cam, so that u = X / z and v = Y / z.
        K, W, H = g.K, g.W, g.H
        box = np.array([[a, b, c] for a in (0, S - 1) for b in (0, S - 1) for c in (0, S - 1)], float)
        box = box @ (K @ g.steps).T  # (8, 3)
        base = K @ oc[cand].T  # (3, m)
        if cand.size <= 4096:  # few cells: all 8 corners at once, (3, 8, m), in fewer calls
            c = base[:, None, :] + box.T[:, :, None]
            iz = 1.0 / c[2]
            u = c[0] * iz
            v = c[1] * iz
            umin, umax, vmin, vmax = u.min(axis=0), u.max(axis=0), v.min(axis=0), v.max(axis=0)
        else:
            umin, umax, vmin, vmax = _corner_extremes(base, box)
        # Nearest-pixel rounding is monotone, so the rounded corner extremes bound every voxel's pixel; one more
        # pixel on each side absorbs float32 rounding in the per-voxel kernel.
        u0 = np.floor(umin + 0.5).astype(np.int64) - 1
        u1 = np.floor(umax + 0.5).astype(np.int64) + 1
        v0 = np.floor(vmin + 0.5).astype(np.int64) - 1
        v1 = np.floor(vmax + 0.5).astype(np.int64) + 1
        hit = (u1 >= 0) & (u0 <= W - 1) & (v1 >= 0) & (v0 <= H - 1)
        inside = (u0 >= 0) & (u1 <= W - 1) & (v0 >= 0) & (v1 <= H - 1)
        cu0, cu1 = np.maximum(u0, 0), np.minimum(u1, W - 1)  # = np.clip, without its wrapper
        cv0, cv1 = np.maximum(v0, 0), np.minimum(v1, H - 1)
        np.minimum(cu0, W - 1, out=cu0)
        np.maximum(cu1, 0, out=cu1)
        np.minimum(cv0, H - 1, out=cv0)
        np.maximum(cv1, 0, out=cv1)
        if tables.shared_tiles:
            tiles = tables.min.tiles(cu0, cu1, cv0, cv1)
            mins, maxs = tables.min.reduce_tiles(tiles), tables.max.reduce_tiles(tiles)
        else:
            mins = tables.min.query(cu0, cu1, cv0, cv1)
            maxs = tables.max.query(cu0, cu1, cv0, cv1)
        zlo, zhi = zmin[cand], zmax[cand]
        tau = self.truncation
        lab = np.where(hit & (zlo <= maxs[0]), np.int8(3), np.int8(0))
        free = inside & (zhi <= mins[0] - tau)
        if tables.has_thickness:
            interior = inside & (zlo >= maxs[1] + tau) & (zhi <= mins[1])
            lab[interior & (lab == 3)] = 2
            if tables.carve_behind:
                free |= inside & (zlo >= maxs[2])
        lab[free & (lab == 3)] = 1
        label[cand] = lab
        in_image[cand] = inside
        return label, oc, near, in_image

    def _fuse(self, tables: _PixelTables, K, W, H, cam_T_world, wn, stats: IntegrationStats):
        ops = self._ops
        g = self._geometry(K, W, H, cam_T_world)
        shape = np.array(self.grid.shape)
        sb_label = self._classify(self._sbijk * (_SUPER * _BLOCK), _SUPER * _BLOCK, tables, g)[0]
        label = sb_label[self._sb_of_block]
        nblocks = len(self._bijk)
        near, in_image = np.zeros(nblocks, bool), np.zeros(nblocks, bool)
        oc = np.zeros((nblocks, 3))
        # A superblock labelled uniform (+1 or -1) passes the same tests for each of its blocks (their pixel
        # rectangles, depth ranges and pyramid tiles nest inside its own), so only the blocks of mixed superblocks
        # are classified; the voxel kernel needs the placement of every live block.
        cand = np.flatnonzero((label > 0) if self._kernel_everything else (label == 3))
        label[cand], oc[cand], near[cand], in_image[cand] = self._classify(self._bijk[cand] * _BLOCK, _BLOCK, tables, g)
        # Premultiplied projection: (X, Y, z) = P @ p_cam gives the padded table's column and row as X / z, Y / z
        # (pixel centre + 0.5 for the rounding + 1 for the padding), affine in the voxel position like p_cam.
        P = np.array([[K[0, 0], 0, K[0, 2] + 1.5], [0, K[1, 1], K[1, 2] + 1.5], [0, 0, 1.0]])
        frame = dict(
            D=ops.asarray(tables.D.ravel()),
            Zl=ops.asarray(tables.Zl.ravel()),
            Bk=ops.asarray(tables.Bk.ravel()) if tables.has_thickness else None,
            P=P, W=W, H=H, wn=wn, inv_tau=1.0 / self.truncation,
            float_pix=ops.name == "numpy" and (W + 2) * (H + 2) < (1 << 24),
            local={S: cs.local_projected(P @ g.steps) for S, cs in self._cells.items()},
        )
        stats.blocks_uniform = int(np.isin(label, (1, 2)).sum())
        stats.blocks_mixed = int((label == 3).sum())
        if self._kernel_everything:
            ids = np.flatnonzero(label > 0)
            stats.voxels_updated += self._run_kernel(self._bijk[ids] * _BLOCK, oc[ids], near[ids] | self._partial[ids],
                                                     in_image[ids], _BLOCK, frame, chunk=(1 << 22) // _B3)
            return
        for code, phi in ((1, 1.0), (2, -1.0)):
            stats.voxels_updated += self._update_runs(label == code, phi, wn)
        mixed = np.flatnonzero(label == 3)
        if mixed.size == 0:
            return
        # Refine mixed blocks into 4^3 sub-cells: most of a mixed block is usually still uniform or skippable.
        sub = ((self._bijk[mixed] * _BLOCK)[:, None, :] + _SUB_OFFSETS[None]).reshape(-1, 3)
        sub = sub[np.all(sub < shape, axis=1)]
        slab, soc, snear, sin = self._classify(sub, _SUB, tables, g)
        partial = np.any(sub + _SUB > shape, axis=1)
        big = ops.name != "numpy"  # torch pays per call, NumPy per cache miss
        for code, phi in ((1, 1.0), (2, -1.0)):
            pick = (slab == code) & ~partial & ~snear
            if pick.any():
                stats.voxels_updated += self._update_cells(sub[pick], _SUB, phi, wn, chunk=65536 if big else 1024)
        pick = (slab == 3) | ((slab > 0) & (partial | snear))
        stats.voxels_updated += self._run_kernel(sub[pick], soc[pick], (snear | partial)[pick], sin[pick], _SUB, frame,
                                                 chunk=16384 if big else 512)

    def _run_kernel(self, ijk, oc, special, in_image, S, frame, chunk) -> int:
        """Per-voxel update of the cells ``ijk``: cells flagged ``special`` take the guarded path, cells wholly
        inside the image skip the clamping. Chunks touch disjoint voxels, so they run on the worker threads."""
        tasks = []
        for guarded, clamp, sel in ((False, False, ~special & in_image), (False, True, ~special & ~in_image),
                                    (True, True, special)):
            cijk, coc = ijk[sel], oc[sel]
            for s in range(0, len(cijk), chunk):
                tasks.append((cijk[s : s + chunk], coc[s : s + chunk], S, frame, guarded, clamp))
        return self._map(self._voxel_kernel, tasks)

    def _map(self, fn, tasks) -> int:
        """Sum of ``fn(*task)`` over ``tasks`` (see :meth:`_run`)."""
        return sum(self._run(fn, tasks))

    def _update_runs(self, sel: np.ndarray, phi: float, wn: float) -> int:
        """Apply a constant ``phi`` to every 8^3 block where ``sel`` (flat over blocks) holds, merging consecutive
        blocks along z into one slab, and equal runs on consecutive block rows along y."""
        nbx, nby, nbz = self._nb
        if not sel.any():
            return 0
        m = np.zeros((nbx * nby, nbz + 2), dtype=np.int8)
        m[:, 1:-1] = sel.reshape(nbx * nby, nbz)
        d = np.diff(m, axis=1)
        rows, starts = np.nonzero(d == 1)
        _, ends = np.nonzero(d == -1)  # same row order as the starts
        # Merge runs with the same z extent on consecutive block rows b of one block column a into one slab
        # (fewer Python-level slab updates; the voxels are the same).
        a, b = np.divmod(rows, nby)
        order = np.lexsort((b, ends, starts, a))
        a, b, starts, ends = a[order], b[order], starts[order], ends[order]
        new = np.ones(len(a), bool)
        new[1:] = (a[1:] != a[:-1]) | (starts[1:] != starts[:-1]) | (ends[1:] != ends[:-1]) | (b[1:] != b[:-1] + 1)
        first = np.flatnonzero(new)
        last = np.append(first[1:], len(a)) - 1
        runs = np.stack([a[first], b[first], b[last] + 1, starts[first], ends[first]], axis=1)
        n_tasks = 1 if self._pool is None else 4 * self._threads
        return self._map(self._slabs, [(part, phi, wn) for part in np.array_split(runs, n_tasks) if len(part)])

    def _slabs(self, runs: np.ndarray, phi: float, wn: float) -> int:
        """``runs``: rows (a, b0, b1, c0, c1), the blocks [a] x [b0, b1) x [c0, c1)."""
        nx, ny, nz = self.grid.shape
        B = _BLOCK
        Sw, Wt = self._S, self._W
        add = wn * phi
        count = 0
        for a, b0, b1, c0, c1 in runs.tolist():
            sl = (slice(a * B, min(a * B + B, nx)), slice(b0 * B, min(b1 * B, ny)), slice(c0 * B, min(c1 * B, nz)))
            Sw[sl] += add
            Wt[sl] += wn
            count += (sl[0].stop - sl[0].start) * (sl[1].stop - sl[1].start) * (sl[2].stop - sl[2].start)
        return count

    def _update_cells(self, ijk: np.ndarray, S: int, phi: float, wn: float, chunk: int) -> int:
        """Apply a constant ``phi`` to every voxel of the (whole, in-grid) cells ``ijk`` without projecting."""
        base = ijk @ self._cells[S].strides
        return self._map(self._cells_chunk, [(base[s : s + chunk], S, phi, wn) for s in range(0, len(base), chunk)])

    def _cells_chunk(self, base: np.ndarray, S: int, phi: float, wn: float) -> int:
        ops = self._ops
        cs = self._cells[S]
        Sf, Wf = self._S.reshape(-1), self._W.reshape(-1)
        vox = (ops.asarray(base)[:, None] + cs.local_flat).reshape(-1)
        sw = ops.take(Sf, vox)
        sw += wn * phi
        ops.put(Sf, vox, sw)
        w = ops.take(Wf, vox)
        w += wn
        ops.put(Wf, vox, w)
        return len(base) * S**3

    def _voxel_kernel(self, ijk: np.ndarray, oc: np.ndarray, S: int, f: dict, guarded: bool, clamp: bool) -> int:
        """Project every voxel of the cells ``ijk`` (n, 3), whose first voxel centres sit at camera coordinates
        ``oc`` (n, 3), and apply the per-voxel rule; returns the number of voxels updated."""
        ops = self._ops
        cs = self._cells[S]
        lX, lY, lz = f["local"][S]
        cb = ops.asarray((oc @ f["P"].T).astype(np.float32))
        z = cb[:, 2:3] + lz  # (n, S^3) camera z of each voxel centre
        if guarded:
            front = z > np.float32(1e-6)
            iz = 1.0 / ops.where(front, z, 1.0)
        else:
            iz = 1.0 / z
        u = cb[:, 0:1] + lX
        u *= iz
        v = cb[:, 1:2] + lY
        v *= iz
        if clamp:  # a projection outside the image lands on the padded table's invalid border
            ops.clip_(u, 0.0, f["W"] + 1.0)
            ops.clip_(v, 0.0, f["H"] + 1.0)
        if f["float_pix"]:  # u, v >= 0 here, so truncation is the floor; the sum is an integer below 2^24
            np.trunc(v, out=v)
            v *= np.float32(f["W"] + 2)
            v += np.trunc(u, out=u)
            pix = v.astype(np.intp)
        else:
            pix = ops.to_index(v) * (f["W"] + 2) + ops.to_index(u)
        cond = z <= ops.take(f["Zl"], pix)
        if guarded:
            cond &= front
            for a in range(3):
                start = ops.asarray(ijk[:, a].astype(np.int64))[:, None]
                cond &= (start + cs.local_ijk[a]) < self.grid.shape[a]
        sel = ops.nonzero(cond)
        n = ops.count(sel)
        if n == 0:
            return 0
        zs = z.reshape(-1)[sel]
        ps = pix.reshape(-1)[sel]
        phi = ops.take(f["D"], ps)
        phi -= zs
        phi *= f["inv_tau"]
        ops.clip_(phi, -1.0, 1.0)
        if f["Bk"] is not None:
            back = zs - ops.take(f["Bk"], ps)
            back *= f["inv_tau"]
            ops.clip_(back, -1.0, 1.0)
            ops.maximum_(phi, back)
        base = ops.asarray(ijk @ cs.strides)
        vox = (base[:, None] + cs.local_flat).reshape(-1)[sel]  # flat storage index of each selected voxel
        Sf, Wf = self._S.reshape(-1), self._W.reshape(-1)
        if f["wn"] != 1.0:
            phi *= f["wn"]
        phi += ops.take(Sf, vox)
        ops.put(Sf, vox, phi)
        w = ops.take(Wf, vox)
        w += f["wn"]
        ops.put(Wf, vox, w)
        return n

    # --- persistence --------------------------------------------------------------------------------------------

    def save(self, path) -> None:
        """Write the volume to ``path``: ``.npz`` (compressed NumPy) or ``.h5`` / ``.hdf5`` (HDF5, LZF).

        Stored: ``tsdf`` and ``weight`` (nx, ny, nz) float32, ``bounds_min``/``bounds_max`` (3,) float64 metres,
        ``voxel_size``, ``truncation`` (metres), ``carve_behind``, ``frames_integrated``, and the format name and
        version. Written to a temporary file in the same folder, then renamed (never half-written).
        """
        path = Path(path)
        kind = _file_kind(path)
        meta = dict(
            format=FILE_FORMAT,
            version=FILE_VERSION,
            bounds_min=self.grid.origin,
            bounds_max=self.grid.bounds_max,
            voxel_size=self.grid.voxel_size,
            truncation=self.truncation,
            carve_behind=self.carve_behind,
            frames_integrated=self.frames_integrated,
        )
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                if kind == "npz":
                    tsdf, weight = np.ascontiguousarray(self.tsdf), np.ascontiguousarray(self.weight)
                    np.savez_compressed(fh, tsdf=tsdf, weight=weight, **meta)
                else:
                    import h5py

                    with h5py.File(fh, "w") as h:
                        h.create_dataset("tsdf", data=self.tsdf, compression="lzf", chunks=True)
                        h.create_dataset("weight", data=self.weight, compression="lzf", chunks=True)
                        for k, val in meta.items():
                            h.attrs[k] = val
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise

    @classmethod
    def load(cls, path, device="auto") -> "TSDFVolume":
        """Read a volume written by :meth:`save` (raises ``ValueError`` naming the file and field if malformed)."""
        path = Path(path)
        kind = _file_kind(path)
        if kind == "npz":
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        else:
            import h5py

            with h5py.File(path, "r") as h:
                data = {k: h[k][()] for k in ("tsdf", "weight") if k in h}
                data.update({k: h.attrs[k] for k in h.attrs})
        for key in ("format", "version", "tsdf", "weight", "bounds_min", "bounds_max", "voxel_size", "truncation"):
            if key not in data:
                raise ValueError(f"{path}: missing field {key!r} (not an {FILE_FORMAT} file)")
        fmt = data["format"]
        fmt = fmt.decode() if isinstance(fmt, bytes) else str(fmt)
        if fmt != FILE_FORMAT:
            raise ValueError(f"{path}: field 'format' is {fmt!r}, expected {FILE_FORMAT!r}")
        if int(data["version"]) > FILE_VERSION:
            raise ValueError(f"{path}: field 'version' is {int(data['version'])}, this reader knows <= {FILE_VERSION}")
        vol = cls(
            data["bounds_min"], data["bounds_max"], float(data["voxel_size"]), float(data["truncation"]),
            carve_behind=bool(data.get("carve_behind", False)), device=device,
        )
        for key in ("tsdf", "weight"):
            if data[key].shape != vol.grid.shape:
                raise ValueError(f"{path}: field {key!r} has shape {data[key].shape}, the bounds give {vol.grid.shape}")
        nx, ny, nz = vol.grid.shape
        w = data["weight"].astype(np.float32)
        sums = np.where(w > 0, data["tsdf"].astype(np.float32) * w, np.float32(0)).astype(np.float32)
        vol._S[:nx, :ny, :nz] = vol._ops.asarray(sums)
        vol._W[:nx, :ny, :nz] = vol._ops.asarray(w)
        vol._invalidate()
        vol.frames_integrated = int(data.get("frames_integrated", 0))
        return vol

    def __repr__(self) -> str:
        return (
            f"TSDFVolume(shape={self.grid.shape}, voxel_size={self.grid.voxel_size:g}, truncation={self.truncation:g}, "
            f"bounds_min={self.bounds_min.tolist()}, bounds_max={self.bounds_max.tolist()}, device={self._ops.name!r}, "
            f"frames={self.frames_integrated})"
        )


def _corner_extremes(base: np.ndarray, box: np.ndarray):
    """Min and max of ``u = X / z`` and ``v = Y / z`` over the 8 corners ``base + box[j]`` ((3, m) and (8, 3),
    premultiplied image coordinates), one corner at a time so that the temporaries stay (m,) and in cache."""
    m = base.shape[1]
    iz = np.empty(m)
    u = np.empty(m)
    v = np.empty(m)
    for j, (bx, by, bz) in enumerate(box.tolist()):
        np.add(base[2], bz, out=iz)
        np.divide(1.0, iz, out=iz)
        np.add(base[0], bx, out=u)
        u *= iz
        np.add(base[1], by, out=v)
        v *= iz
        if j == 0:
            umin, umax, vmin, vmax = u.copy(), u.copy(), v.copy(), v.copy()
        else:
            np.minimum(umin, u, out=umin)
            np.maximum(umax, u, out=umax)
            np.minimum(vmin, v, out=vmin)
            np.maximum(vmax, v, out=vmax)
    return umin, umax, vmin, vmax


def _finite_nonnegative(a: np.ndarray) -> bool:
    """True if every value of ``a`` is finite and >= 0 (two reductions: min and max propagate NaN)."""
    if a.size == 0:
        return True
    lo, hi = a.min(), a.max()
    return bool(np.isfinite(lo) and np.isfinite(hi) and lo >= 0)


def _file_kind(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return "npz"
    if suffix in (".h5", ".hdf5"):
        return "h5"
    raise ValueError(f"path: {path} must end in .npz, .h5 or .hdf5")
