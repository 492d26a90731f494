"""The fusion engine: runs one frame's update on a volume's storage (what :meth:`TSDFVolume.integrate` dispatches to).

One engine is built in, ``"numba"``: the compiled CPU kernels of :mod:`xsection_toolkit.fusion.kernels` (float64
projection, block culling), shared out over worker threads. :class:`~xsection_toolkit.fusion.TSDFVolume` selects
it with ``device="auto"`` (the default) or ``device="cpu"``; any other ``device`` is refused by
:func:`make_engine`. There is no GPU engine: an array-pass engine (NumPy / torch, CUDA) was removed because no
GPU measurement showed that it earns its place beside the compiled kernel. Should one come back, CUDA is to be an
explicit ``device`` choice, never what ``"auto"`` picks.

Storage (shared by the volume and the engine): two float32 arrays ``sum(w phi)`` and ``sum(w)``, padded to whole
8^3 blocks (:attr:`NumbaEngine.storage_shape`); the padding is never updated and never exposed.
"""

from __future__ import annotations

import os

import numpy as np

from xsection_toolkit.fusion import kernels
from xsection_toolkit.fusion.grid import VoxelGrid

__all__ = ["DEVICES", "ENGINES", "NumbaEngine", "make_engine", "frame_placement", "default_threads"]

DEVICES = ("auto", "cpu")  # the accepted ``device`` values; both select the numba engine
ENGINES = ("numba",)  # the engines built in

_POOLS: dict = {}


def default_threads() -> int:
    """Worker threads when ``threads=None``: one per CPU this process may use."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _shared_pool(n: int):
    """One shared pool per thread count: volumes are cheap to create, threads are not."""
    from concurrent.futures import ThreadPoolExecutor

    if n not in _POOLS:
        _POOLS[n] = ThreadPoolExecutor(max_workers=n, thread_name_prefix="xsection-fusion")
    return _POOLS[n]


def make_engine(device, grid: VoxelGrid, threads=None) -> "NumbaEngine":
    """The engine for ``device`` ("auto" or "cpu": the numba CPU kernel) on ``grid`` with ``threads`` workers."""
    if not (isinstance(device, str) and device in DEVICES):
        raise ValueError(
            f"device: expected one of {DEVICES} (both run the numba CPU kernel, the only engine built in: "
            f"{', '.join(ENGINES)}), got {device!r}; no GPU engine is built in (CUDA and array back ends such as "
            "'numpy' or torch are not available)"
        )
    if not kernels.available():
        raise ImportError("the fusion engine needs numba (a required dependency of xsection-toolkit), which does not "
                          "import here")
    return NumbaEngine(grid, threads)


def frame_placement(grid: VoxelGrid, cam_T_world: np.ndarray):
    """Camera-frame placement of ``grid`` for one frame (float64): ``c0`` (3,), the camera coordinates of voxel
    (0, 0, 0)'s centre, and ``steps`` (3, 3), column ``a`` the camera-frame displacement of one voxel along world
    axis ``a``."""
    R, t = cam_T_world[:3, :3], cam_T_world[:3, 3]
    vs = grid.voxel_size
    return R @ (grid.origin + 0.5 * vs) + t, R * vs


class NumbaEngine:
    """The compiled CPU kernels (:mod:`xsection_toolkit.fusion.kernels`) on worker threads.

    ``threads``: workers (``None``: :func:`default_threads`). Each frame's blocks are split into interleaved rows
    along x, one share per thread; shares touch disjoint voxels, so the volume is the same for any count. The
    kernels release the GIL; the calling thread runs one share itself. Not reentrant (per-frame scratch tables
    are recycled): one engine per volume.
    """

    name = "numba"

    def __init__(self, grid: VoxelGrid, threads=None):
        if threads is None:
            threads = default_threads()
        if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 1:
            raise ValueError(f"threads: must be an integer >= 1 or None, got {threads!r}")
        self.grid = grid
        self.threads = int(threads)
        self._pool = _shared_pool(self.threads) if self.threads > 1 else None
        self._nb = tuple(-(-n // kernels.BLOCK) for n in grid.shape)
        self.storage_shape = tuple(b * kernels.BLOCK for b in self._nb)
        self._buffers = {}  # per-frame pixel pyramid, recycled across frames of one size

    def empty_storage(self) -> np.ndarray:
        """A zeroed (padded) float32 storage array."""
        return np.full(self.storage_shape, 0.0, dtype=np.float32)

    def fuse(self, S, Wt, depth, thick, mask, K, cam_T_world, tau, wn, carve_behind, intervals=None):
        """Add one frame to the storage ``S`` (``sum(w phi)``) and ``Wt`` (``sum(w)``) in place.

        ``depth``: (H, W) float32 metres, 0 = no measurement; ``thick``: (H, W) float32 or None; ``mask``: (H, W)
        bool or None; ``K``: (3, 3) float64; ``cam_T_world``: (4, 4) float64 rigid; ``tau``: truncation (metres);
        ``wn``: frame weight; ``carve_behind``: see :class:`~xsection_toolkit.fusion.TSDFVolume`; ``intervals``:
        (H, W, L, 2) float32 solid intervals or None (then ``depth`` is their first entry and ``thick`` is None).
        Inputs are checked by the volume. Returns ``(voxels updated, blocks updated uniformly, blocks projected
        voxel by voxel)``.
        """
        H, W = depth.shape
        c0, steps = frame_placement(self.grid, cam_T_world)
        c0, steps = np.ascontiguousarray(c0), np.ascontiguousarray(steps)
        depth = np.ascontiguousarray(depth)
        thick = np.zeros((0, 0), np.float32) if thick is None else np.ascontiguousarray(thick)
        mask = np.zeros((0, 0), bool) if mask is None else np.ascontiguousarray(mask)
        # One array type for both routes (one compiled kernel): an empty (0, 0, 1, 2) block means "no intervals".
        ivals = np.zeros((0, 0, 1, 2), np.float32) if intervals is None else np.ascontiguousarray(intervals)
        carve_behind = bool(carve_behind)
        offsets, widths, heights = kernels.pyramid_shape(H, W)
        n_tiles = int(offsets[-1] + heights[-1] * widths[-1])
        table = self._buffers.get("pyramid")
        if table is None or len(table) != n_tiles:
            table = self._buffers["pyramid"] = np.empty((n_tiles, kernels.CHANNELS))
        self._split(kernels.pyramid_tiles, int(heights[0]),
                    (depth, thick, mask, ivals, tau, carve_behind), lead=(table, int(widths[0])))
        z_top = kernels.pyramid_levels(table, offsets, widths, heights)
        shape = np.array(self.grid.shape, dtype=np.int64)
        counts = self._split(kernels.fuse_blocks, self._nb[0],
                             (shape, c0, steps, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), depth,
                              thick, mask, ivals, tau, wn, carve_behind, table, offsets, widths, z_top),
                             lead=(S, Wt))
        voxels, uniform, mixed = np.sum(counts, axis=0).tolist()
        return voxels, uniform, mixed

    def _split(self, kernel, n, args, lead=()):
        """``kernel(*lead, start, n, step, *args)`` for ``start`` in ``range(step)``: interleaved rows of ``range(n)``
        (so that uneven work, e.g. a frustum, spreads evenly), one share per worker thread; returns the list of
        results."""
        step = 1 if self._pool is None else max(1, min(n, self.threads))
        return self._run(kernel, [lead + (s, n, step) + args for s in range(step)])

    def _run(self, fn, tasks) -> list:
        """``[fn(*task) for task in tasks]``, on the worker threads when there are several (the kernels release the
        GIL, so independent tasks overlap); the calling thread runs the last task instead of waiting idle."""
        if self._pool is None or len(tasks) < 2:
            return [fn(*t) for t in tasks]
        futures = [self._pool.submit(fn, *t) for t in tasks[:-1]]
        last = fn(*tasks[-1])
        return [f.result() for f in futures] + [last]
