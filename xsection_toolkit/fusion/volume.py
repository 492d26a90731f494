"""Thickness-enhanced TSDF fusion (the paper's "Enhanced TSDF Fusion") and the depth-only baseline ("DF").

Grid
    :class:`~xsection_toolkit.fusion.grid.VoxelGrid`: axis-aligned in the world frame, cubic voxels of
    ``voxel_size`` metres. Voxel ``(i, j, k)`` is the cube ``[origin + (i, j, k) * voxel_size, origin + (i + 1,
    j + 1, k + 1) * voxel_size)``; its value lives at the cube's **centre** ``origin + (i + 0.5, j + 0.5, k + 0.5)
    * voxel_size`` (Open3D's ``UniformTSDFVolume`` uses the same placement). Arrays are indexed ``[i, j, k]`` =
    ``[x, y, z]``.

Per-frame update (one pixel ray, all quantities planar z in metres, ``tau`` = ``truncation``)
    A voxel centre ``p`` is moved into the camera frame, ``(x, y, z) = camera_from_world @ p``, and projected
    with ``u = fx x / z + cx``, ``v = fy y / z + cy``. It takes the **nearest pixel**: column
    ``floor(u + 0.5)``, row ``floor(v + 0.5)`` (the pixel whose square ``[u - .5, u + .5)`` contains the
    projection, the convention of :mod:`xsection_toolkit.dataset_spec.camera`); voxels with ``z <= 0`` or outside
    the image are not updated. With ``d`` the depth and ``t`` the thickness of that pixel:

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

    - **uncertain thickness** (``thickness_sigma_m`` given, e.g. the trainer's ``--uncertainty`` head): a pixel
      whose predicted thickness std exceeds ``max_sigma_ratio`` times its thickness, ``sigma > r t`` (default
      ``r = DEFAULT_MAX_SIGMA_RATIO = 1``: past it the thickness is not known to better than itself), gets the
      **DF update**: the front-surface ramp up to ``d + tau``, and no interior or back surface. Implemented by setting ``t = 0`` on such pixels before the kernel, which
      is exactly the DF rule above (the kernel's ``t > 0`` test falls through to ``z > d + tau -> skip``, and its
      per-tile limits use ``d + tau`` for ``t == 0``). Pixels with ``sigma <= r t`` keep the thickness update
      unchanged; ``sigma == 0`` everywhere is the plain thickness update. Why relative: a back surface that is
      uncertain by more than the thickness itself cannot be told from the front, and writing ``-1`` up to an
      overestimated back surface is what costs thickness fusion its precision.

    - **solid intervals** (``intervals_m`` (H, W, L, 2), e.g. a renderer's ``layers``: the first L spans
      ``(z_entry, z_exit)`` along the ray where it is inside matter, planar z in metres, sorted, zeros where there
      is none): each interval ``(e_k, x_k)`` with ``x_k > e_k`` has the thickness profile
      ``phi_k = max((e_k - z) / tau, (z - x_k) / tau)`` (front ramp, ``-1`` inside, back ramp), and the ray takes
      the union, ``phi = clip(min_k phi_k, -1, 1)``: ``+1`` in front of the first entry, the paper's ramps at
      every entry and exit, ``-1`` inside each interval, **free space** (``+1``) between an exit and the next
      entry once they are more than ``2 tau`` apart (a closer gap is a "Λ" with its zero crossings at the exit
      and the entry, the mirror of the overlap case above), and **unknown** (not updated) behind
      ``x_last + tau``, the last interval's back ramp (``carve_behind=True`` writes ``+1`` there, as above).
      A **zero-length** interval ``e == x > 0`` is a surface whose back is not known, allowed only as the ray's
      last interval: its front ramp only, and nothing updated behind ``e + tau`` (the DF rule). The first entry
      is the depth (the volume reads it from ``intervals_m[..., 0, 0]``, 0 = no measurement); ``mask`` applies
      as for depth. With ``L = 1`` and intervals ``(d, d + t)`` (``(d, d)`` where ``t == 0``) this is exactly the
      thickness rule above. Intervals replace ``thickness_m``; ``thickness_sigma_m`` does not combine with them
      (it describes one thickness per pixel, not each interval's ends) and is refused.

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

    Engine (``device``): one is built in, the numba kernels of :mod:`xsection_toolkit.fusion.kernels` (float64
    projection) on worker threads, dispatched by :mod:`xsection_toolkit.fusion.engine`. ``device="auto"`` (the
    default) and ``"cpu"`` both select it on every machine; there is no GPU engine, and any other value is a
    ``ValueError``.
"""

from __future__ import annotations

import math
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from xsection_toolkit.dataset_spec.camera import check_intrinsics, invert_rigid, transform_points, unproject
from xsection_toolkit.dataset_spec.files import atomic_write
from xsection_toolkit.dataset_spec.npz import NpzError, read_npz
from xsection_toolkit.fusion.engine import make_engine
from xsection_toolkit.fusion.grid import VoxelGrid

__all__ = [
    "OCCUPANCY_RULES",
    "UNKNOWN",
    "FREE",
    "OCCUPIED",
    "TSDFVolume",
    "IntegrationStats",
    "OutOfBoundsWarning",
]

OCCUPANCY_RULES = ("paper", "inside")
# Keep a pixel's thickness update while sigma <= this * thickness. 1 (signal to noise 1), not 0.5: a calibrated
# head's sigma is the size of its error, about 0.7 of the mean thickness on the learning benchmark, so 0.5 sent
# almost every pixel to the DF update (BENCHMARKS.md, learning: uncertainty threshold on a second sequence).
DEFAULT_MAX_SIGMA_RATIO = 1.0
UNKNOWN, FREE, OCCUPIED = -1, 0, 1
FILE_FORMAT = "xsection-tsdf"
FILE_VERSION = 1


class OutOfBoundsWarning(UserWarning):
    """A frame's measured surface lies (mostly) outside the volume: bounds that do not contain the object."""


@dataclass
class IntegrationStats:
    """What one :meth:`TSDFVolume.integrate` call did.

    - ``voxels_updated``: voxels whose weight grew.
    - ``blocks_uniform`` / ``blocks_mixed``: 8^3 blocks updated as slabs / projected voxel by voxel.
    - ``fraction_outside``: share of the frame's measured surface points (a pixel grid subsample) outside the grid.
    - ``seconds``: wall time of the call.
    - ``thickness_dropped``: thickness pixels given the DF update because their ``thickness_sigma_m`` was too large.
    """

    voxels_updated: int
    blocks_uniform: int
    blocks_mixed: int
    fraction_outside: float
    seconds: float
    thickness_dropped: int = 0


class TSDFVolume:
    """Dense TSDF volume with the paper's thickness update (see the module docstring for the exact rules).

    Parameters
    ----------
    bounds_min, bounds_max : (3,) metres, world frame; the grid starts at ``bounds_min`` (see
        :meth:`VoxelGrid.from_bounds` for how the shape is rounded).
    voxel_size : metres.
    truncation : ``tau`` in metres (> 0); a few voxels is typical (the Voxlets data: 25 mm at 5 mm voxels).
    carve_behind : also write ``phi = +1`` behind ``d + t + tau`` on thickness pixels (the literal paper reading).
    device : "auto" (default) or "cpu": both run the compiled numba CPU kernel
        (:mod:`xsection_toolkit.fusion.kernels`), the only engine built in, on every machine. Any other value (e.g.
        "cuda", "numpy") raises ``ValueError``: there is no GPU engine.
    threads : worker threads of the kernel. ``None`` (default): one per CPU this process may use. Threads work on
        disjoint voxels, so the volume is the same for any count.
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
        need, have = math.prod(self.grid.shape) * BYTES_PER_VOXEL, _physical_memory()
        if have and need > have:
            raise ValueError(f"voxel_size (--voxel-size): {self.grid.voxel_size:g} m gives {self.grid.shape} voxels, "
                             f"{need / 2**30:.1f} GiB for the volume, more than this machine's "
                             f"{have / 2**30:.1f} GiB of memory; use larger voxels or smaller bounds")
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
        self._engine = make_engine(device, self.grid, threads)
        self.frames_integrated = 0
        self._alloc()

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
        self._S = self._engine.empty_storage()
        self._W = self._engine.empty_storage()
        self._invalidate()

    def _invalidate(self):
        self._tsdf_cache = None
        self._host_cache = None

    def reset(self) -> None:
        """Forget every frame (all voxels unknown again)."""
        self._alloc()
        self.frames_integrated = 0

    def _view(self, name):
        """Read-only (nx, ny, nz) view of a storage array (without the block padding)."""
        nx, ny, nz = self.grid.shape
        if self._host_cache is None:
            self._host_cache = {}
        if name not in self._host_cache:
            a = getattr(self, name)[:nx, :ny, :nz]
            a.flags.writeable = False  # writes would silently desynchronise the two sums
            self._host_cache[name] = a
        return self._host_cache[name]

    @property
    def tsdf(self) -> np.ndarray:
        """(nx, ny, nz) float32 read-only normalised TSDF in [-1, 1]; 1 where no frame has observed a voxel."""
        if self._tsdf_cache is None:
            w = self.weight
            t = np.ones(w.shape, np.float32)
            np.divide(self._view("_S"), w, out=t, where=w > 0)
            t.flags.writeable = False
            self._tsdf_cache = t
        return self._tsdf_cache

    @property
    def weight(self) -> np.ndarray:
        """(nx, ny, nz) float32 read-only accumulated weight per voxel (0 = never observed)."""
        return self._view("_W")

    @property
    def shape(self) -> tuple:
        """Grid shape ``(nx, ny, nz)`` in voxels."""
        return self.grid.shape

    @property
    def voxel_size(self) -> float:
        """Voxel edge in metres."""
        return self.grid.voxel_size

    @property
    def bounds_min(self) -> np.ndarray:
        """(3,) float64 minimum corner of the grid, metres."""
        return self.grid.bounds_min

    @property
    def bounds_max(self) -> np.ndarray:
        """(3,) float64 maximum corner of the grid, metres."""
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
        import trimesh

        from xsection_toolkit.fusion.mesh import surface_nets

        verts, faces = surface_nets(self.tsdf, self.observed(), float(level))
        verts = self.grid.origin + (verts + 0.5) * self.grid.voxel_size
        mesh = trimesh.Trimesh(vertices=verts, faces=faces, process=False)
        mesh.remove_unreferenced_vertices()  # cells on the edge of the observed region that no quad closes
        return mesh

    # --- integration --------------------------------------------------------------------------------------------

    def integrate(self, depth_m, K, world_from_camera, thickness_m=None, mask=None, weight=1.0,
                  thickness_sigma_m=None, max_sigma_ratio=DEFAULT_MAX_SIGMA_RATIO, intervals_m=None) -> IntegrationStats:
        """Fuse one frame.

        Parameters
        ----------
        depth_m : (H, W) float, planar depth in metres; 0 = no measurement (skipped). NaN, infinite or negative
            values are an error. Must be None when ``intervals_m`` is given (their first entries are the depth).
        K : (3, 3) intrinsics, pixels, pixel centres at integer coordinates.
        world_from_camera : (4, 4) rigid pose, OpenCV camera axes.
        thickness_m : optional (H, W) float metres (``z_exit - z_entry``); 0 where there is none (DF update there).
        mask : optional (H, W) bool; only pixels where it is true contribute (e.g. object-only fusion).
        weight : weight ``w_new`` of this frame (> 0).
        thickness_sigma_m : optional (H, W) float metres, the thickness's standard deviation (needs
            ``thickness_m``); pixels with ``sigma > max_sigma_ratio * thickness`` get the DF update (module docstring,
            "uncertain thickness").
        max_sigma_ratio : the relative threshold (> 0) of that rule.
        intervals_m : optional (H, W, L, 2) float, metres, planar z: per pixel the first L solid intervals
            ``(z_entry, z_exit)`` along its ray, sorted front to back, ``(0, 0)`` where there is none (module
            docstring, "solid intervals"). Checked: finite and >= 0, ``entry <= exit``, no exit without an entry,
            no interval after a missing one, ``entry_k+1 >= exit_k`` (no overlap; touching is allowed), a
            zero-length interval only as the last. Excludes ``depth_m``, ``thickness_m`` and ``thickness_sigma_m``.

        Returns :class:`IntegrationStats`. Warns :class:`OutOfBoundsWarning` when more than ``warn_outside`` of
        the frame's measured points (a pixel grid subsample of the valid, masked depth) fall outside the grid.
        """
        t0 = time.perf_counter()
        intervals = None
        if intervals_m is not None:
            for name, val in (("depth_m", depth_m), ("thickness_m", thickness_m),
                              ("thickness_sigma_m", thickness_sigma_m)):
                if val is not None:
                    hint = (" (pass depth_m=None: the intervals' first entries are the depth)" if name == "depth_m"
                            else " (it describes one thickness per pixel, not the ends of each interval)"
                            if name == "thickness_sigma_m" else " (the intervals hold the back surfaces)")
                    raise ValueError(f"{name}: cannot be combined with intervals_m{hint}")
            intervals = _check_intervals(intervals_m)
            depth_m = np.ascontiguousarray(intervals[..., 0, 0])
        elif depth_m is None:
            raise ValueError("depth_m: required (an (H, W) image) unless intervals_m is given")
        depth, thick, mask, valid = self._check_frame(depth_m, thickness_m, mask)
        dropped = 0
        if thickness_sigma_m is not None:
            thick, dropped = self._drop_uncertain(thick, thickness_sigma_m, max_sigma_ratio, valid)
        H, W = depth.shape
        K = np.asarray(K, dtype=np.float64)
        check_intrinsics(K, W, H, where="K")
        cam_T_world = invert_rigid(world_from_camera, "world_from_camera")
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
        stats = IntegrationStats(0, 0, 0, frac, 0.0, dropped)
        if valid.any():
            voxels, uniform, mixed = self._engine.fuse(self._S, self._W, depth, thick, mask, K, cam_T_world,
                                                       self.truncation, wn, self.carve_behind, intervals)
            stats.voxels_updated += voxels
            stats.blocks_uniform += uniform
            stats.blocks_mixed += mixed
            self.frames_integrated += 1
            self._invalidate()
        stats.seconds = time.perf_counter() - t0
        return stats

    @staticmethod
    def _drop_uncertain(thick, thickness_sigma_m, max_sigma_ratio, valid):
        """(thickness with 0 where ``sigma > ratio * t``, number of such measured thickness pixels)."""
        if thick is None:
            raise ValueError("thickness_sigma_m: given without thickness_m")
        sigma = np.asarray(thickness_sigma_m)
        if sigma.shape != thick.shape:
            raise ValueError(f"thickness_sigma_m: shape {sigma.shape} does not match thickness_m {thick.shape}")
        sigma = sigma.astype(np.float32, copy=False)
        if not _finite_nonnegative(sigma):
            raise ValueError(f"thickness_sigma_m: {int(np.count_nonzero(~(np.isfinite(sigma) & (sigma >= 0))))} "
                             "NaN, infinite or negative values")
        ratio = float(max_sigma_ratio)
        if not (math.isfinite(ratio) and ratio > 0):
            raise ValueError(f"max_sigma_ratio: must be a finite number > 0, got {max_sigma_ratio!r}")
        drop = (thick > 0) & (sigma > np.float32(ratio) * thick)
        return np.where(drop, np.float32(0), thick), int(np.count_nonzero(drop & valid))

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
        pc = unproject(K, np.stack([u, v], axis=1), z)
        pw = transform_points(np.asarray(world_from_camera, dtype=np.float64), pc)
        return float(1.0 - self.grid.contains(pw).mean())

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
        # A file object: savez and h5py take the format from the call, not from the temporary name.
        with atomic_write(path, per_thread=True) as tmp, open(tmp, "wb") as fh:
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

    @classmethod
    def load(cls, path, device="auto") -> "TSDFVolume":
        """Read a volume written by :meth:`save` (raises ``ValueError`` naming the file and field if malformed)."""
        path = Path(path)
        kind = _file_kind(path)
        try:
            if kind == "npz":
                data = read_npz(path, what=f"{FILE_FORMAT} volume")  # bounded before it unpacks
            else:
                import h5py

                with h5py.File(path, "r") as h:
                    data = {k: h[k][()] for k in ("tsdf", "weight") if k in h}
                    data.update({k: h.attrs[k] for k in h.attrs})
        except (FileNotFoundError, NpzError):
            raise
        except Exception as exc:  # HDF5 and EOF errors of a truncated or foreign file
            raise ValueError(f"{path}: not a readable {FILE_FORMAT} file (truncated or foreign: "
                             f"{type(exc).__name__}: {exc})") from None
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
        vol._S[:nx, :ny, :nz] = sums
        vol._W[:nx, :ny, :nz] = w
        vol._invalidate()
        vol.frames_integrated = int(data.get("frames_integrated", 0))
        return vol

    def __repr__(self) -> str:
        return (
            f"TSDFVolume(shape={self.grid.shape}, voxel_size={self.grid.voxel_size:g}, truncation={self.truncation:g}, "
            f"bounds_min={self.bounds_min.tolist()}, bounds_max={self.bounds_max.tolist()}, "
            f"engine={self._engine.name!r}, frames={self.frames_integrated})"
        )


def _check_intervals(intervals_m) -> np.ndarray:
    """``intervals_m`` as a C-contiguous (H, W, L, 2) float32 array, or ``ValueError`` naming what is wrong (the
    count and the first offending pixel ``[row, col, layer]``)."""
    iv = np.asarray(intervals_m)
    if iv.ndim != 4 or iv.shape[3] != 2 or iv.shape[2] < 1:
        raise ValueError(f"intervals_m: expected shape (H, W, L, 2) with L >= 1 (z_entry, z_exit per layer), got "
                         f"{iv.shape}")
    if not (np.issubdtype(iv.dtype, np.floating) or np.issubdtype(iv.dtype, np.integer)):
        raise ValueError(f"intervals_m: expected a float array, got dtype {iv.dtype}")
    iv = np.ascontiguousarray(iv, dtype=np.float32)

    def fail(bad, what, layer_offset=0):
        n = int(np.count_nonzero(bad))
        if n:
            first = [int(i) for i in np.argwhere(bad)[0][:3]]
            first[2] += layer_offset
            raise ValueError(f"intervals_m: {n} {what} (first at [row, col, layer] = {first})")

    if not _finite_nonnegative(iv):
        fail(~np.isfinite(iv), "NaN or infinite values")
        fail(iv < 0, "negative values (planar z >= 0; 0 = no interval)")
    entry, exit_ = iv[..., 0], iv[..., 1]
    fail(entry > exit_, "intervals with entry > exit")
    fail((entry == 0) & (exit_ > 0), "exits without an entry (an interval is (0, 0) or starts at z > 0)")
    present = entry > 0
    fail(present[:, :, 1:] & ~present[:, :, :-1], "intervals after a missing one (zeros come last)", 1)
    fail(present[:, :, 1:] & (entry[:, :, 1:] < exit_[:, :, :-1]),
         "overlapping or unsorted intervals (entry < the previous interval's exit)", 1)
    fail(present[:, :, 1:] & (exit_[:, :, :-1] == entry[:, :, :-1]),
         "zero-length intervals (entry == exit: a surface with an unknown back) before another interval; "
         "one is allowed only as the last")
    return iv


def _finite_nonnegative(a: np.ndarray) -> bool:
    """True if every value of ``a`` is finite and >= 0 (two reductions: min and max propagate NaN)."""
    if a.size == 0:
        return True
    lo, hi = a.min(), a.max()
    return bool(np.isfinite(lo) and np.isfinite(hi) and lo >= 0)


#: Bytes a volume holds per voxel: its two float32 sums (sum(w phi), sum(w)) and the float32 TSDF formed when read.
BYTES_PER_VOXEL = 12


def _physical_memory() -> int:
    """Bytes of physical memory of this machine (0 where the system does not say)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return 0


def _file_kind(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return "npz"
    if suffix in (".h5", ".hdf5"):
        return "h5"
    raise ValueError(f"path: {path} must end in .npz, .h5 or .hdf5")
