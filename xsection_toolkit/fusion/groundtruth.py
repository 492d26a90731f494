"""Solid ground-truth voxelisation on exactly the TSDF grid, and the YCB-Video scene convention.

A voxel is occupied when its **centre** lies inside a (watertight) mesh. The test casts one ray per voxel column
along world +z and takes the parity of the surface crossings below each centre, so its cost grows with the
number of columns and faces, not with the number of voxels. Crossings are found by exact-orientation edge tests
in the xy plane; each edge is evaluated in one canonical direction, so a column passing through an edge shared
by two faces is counted by exactly one of them (or by none, which leaves an odd crossing count: such columns are
cast again from a slightly moved position). Column positions sit 1e-7 voxel off the voxel centres, so a centre
lying exactly on a vertical face is decided consistently; along a column the inside is the half-open interval
``[enter, exit)``.

YCB-Video (PoseCNN): the authors' voxeliser placed every model at ``inverse(rotation_translation_matrix) @ pose_i``
(``rotation_translation_matrix``: (3, 4) world-to-camera of the frame; ``pose_i``: (3, 4) object-to-camera) and
voxelised the scene on 256^3 voxels over x, y in [-0.75, 0.75] m and z in [-0.3, 1.2] m of that world frame
(1.5 m / 256 = 5.86 mm voxels). :func:`ycbv_grid`, :func:`ycbv_world_from_object` and :func:`ycbv_ground_truth`
reproduce that convention.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from xsection_toolkit.dataset_spec.camera import check_pose, invert_rigid
from xsection_toolkit.fusion.grid import VoxelGrid

__all__ = [
    "voxelize_mesh",
    "voxelize_meshes",
    "YCBV_BOUNDS_MIN",
    "YCBV_BOUNDS_MAX",
    "YCBV_RESOLUTION",
    "ycbv_grid",
    "ycbv_world_from_camera",
    "ycbv_world_from_object",
    "ycbv_ground_truth",
]

YCBV_BOUNDS_MIN = (-0.75, -0.75, -0.3)
YCBV_BOUNDS_MAX = (0.75, 0.75, 1.2)
YCBV_RESOLUTION = 256

_PERTURB = np.array([np.sqrt(2.0), np.sqrt(3.0)]) * 1e-7  # column offset, in voxels (irrational directions)


def _grid_of(grid) -> VoxelGrid:
    """Accept a :class:`VoxelGrid` or anything with a ``.grid`` (a :class:`TSDFVolume`)."""
    g = getattr(grid, "grid", grid)
    if not isinstance(g, VoxelGrid):
        raise TypeError(f"grid: expected a VoxelGrid or a TSDFVolume, got {type(grid).__name__}")
    return g


def _as_pose(pose, where) -> np.ndarray:
    T = np.asarray(pose, dtype=np.float64)
    if T.shape == (3, 4):
        T = np.vstack([T, [0.0, 0.0, 0.0, 1.0]])
    return check_pose(T, where)


def _cross2(ax, ay, bx, by):
    return ax * by - ay * bx


def _column_crossings(V, F, grid: VoxelGrid, offset):
    """Crossings of +z column rays with the triangles: (column i, column j, z) arrays."""
    vs, o = grid.voxel_size, grid.origin
    nx, ny, _ = grid.shape
    P = V[F]  # (F, 3, 3)
    ox, oy = o[0] + offset[0] * vs, o[1] + offset[1] * vs
    lo, hi = P.min(axis=1), P.max(axis=1)
    i0 = np.clip(np.ceil((lo[:, 0] - ox) / vs - 0.5), 0, nx).astype(np.int64)
    i1 = np.clip(np.floor((hi[:, 0] - ox) / vs - 0.5), -1, nx - 1).astype(np.int64)
    j0 = np.clip(np.ceil((lo[:, 1] - oy) / vs - 0.5), 0, ny).astype(np.int64)
    j1 = np.clip(np.floor((hi[:, 1] - oy) / vs - 0.5), -1, ny - 1).astype(np.int64)
    ni, nj = np.maximum(i1 - i0 + 1, 0), np.maximum(j1 - j0 + 1, 0)
    cnt = ni * nj
    total = int(cnt.sum())
    if total == 0:
        e = np.zeros(0, dtype=np.int64)
        return e, e, np.zeros(0)
    tri = np.repeat(np.arange(len(F)), cnt)
    local = np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    ii = i0[tri] + local // nj[tri]
    jj = j0[tri] + local % nj[tri]
    px = ox + (ii + 0.5) * vs
    py = oy + (jj + 0.5) * vs
    f = F[tri]
    a, b, c = V[f[:, 0]], V[f[:, 1]], V[f[:, 2]]
    area2 = _cross2(b[:, 0] - a[:, 0], b[:, 1] - a[:, 1], c[:, 0] - a[:, 0], c[:, 1] - a[:, 1])

    def edge(ia, ib):
        # Canonical direction (lower vertex id first) so that two faces sharing an edge see exactly opposite values.
        swap = f[:, ia] > f[:, ib]
        p = np.where(swap[:, None], V[f[:, ib]], V[f[:, ia]])
        q = np.where(swap[:, None], V[f[:, ia]], V[f[:, ib]])
        e = _cross2(q[:, 0] - p[:, 0], q[:, 1] - p[:, 1], px - p[:, 0], py - p[:, 1])
        return np.where(swap, -e, e)

    e_bc, e_ca, e_ab = edge(1, 2), edge(2, 0), edge(0, 1)
    s = np.sign(area2)
    hit = (s != 0) & (e_bc * s > 0) & (e_ca * s > 0) & (e_ab * s > 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        z = (e_bc * a[:, 2] + e_ca * b[:, 2] + e_ab * c[:, 2]) / area2
    return ii[hit], jj[hit], z[hit]


def voxelize_mesh(mesh, grid, pose=None, name=None) -> np.ndarray:
    """Solid voxelisation of one mesh: (nx, ny, nz) bool, True where the voxel centre is inside.

    Parameters
    ----------
    mesh : ``trimesh.Trimesh`` in metres (object frame); must be watertight.
    grid : :class:`VoxelGrid` or :class:`TSDFVolume` (its ``grid``): the result has exactly its shape and origin.
    pose : optional (4, 4) or (3, 4) ``world_from_object``; identity if omitted.
    name : used in error messages (defaults to ``mesh.metadata['name']`` or "mesh").
    """
    g = _grid_of(grid)
    label = name or (getattr(mesh, "metadata", {}) or {}).get("name") or (getattr(mesh, "metadata", {}) or {}).get(
        "file_name"
    ) or "mesh"
    if not hasattr(mesh, "vertices") or not hasattr(mesh, "faces"):
        raise TypeError(f"mesh {label!r}: expected a trimesh.Trimesh, got {type(mesh).__name__}")
    if len(mesh.faces) == 0:
        raise ValueError(f"mesh {label!r}: has no faces")
    if not mesh.is_watertight:
        raise ValueError(
            f"mesh {label!r}: is not watertight (every edge must be shared by exactly two faces); an inside test "
            "needs a closed surface - repair it first (e.g. trimesh.repair.fill_holes) or use a watertight model"
        )
    T = _as_pose(pose if pose is not None else np.eye(4), f"pose of mesh {label!r}")
    V = np.asarray(mesh.vertices, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]
    F = np.asarray(mesh.faces, dtype=np.int64)
    nx, ny, nz = g.shape
    out = np.zeros(g.shape, dtype=bool)
    vs, oz = g.voxel_size, g.origin[2]
    for attempt in range(4):
        ii, jj, z = _column_crossings(V, F, g, _PERTURB * (1 + 7 * attempt))
        col = ii * ny + jj
        order = np.lexsort((z, col))
        col, z = col[order], z[order]
        counts = np.unique(col, return_counts=True)[1]
        if np.all(counts % 2 == 0):
            break
    else:
        raise ValueError(
            f"mesh {label!r}: {int(np.count_nonzero(counts % 2))} voxel columns cross the surface an odd number of "
            "times even after moving the rays (degenerate or self-intersecting mesh)"
        )
    if z.size == 0:
        return out
    # Crossings pair up along each column: (enter, exit), (enter, exit), ...
    za, zb, c = z[0::2], z[1::2], col[0::2]
    k0 = np.clip(np.ceil((za - oz) / vs - 0.5), 0, nz).astype(np.int64)
    # Half-open [enter, exit): a centre exactly on a horizontal face belongs to the solid above it only, so two
    # solids stacked on one face never share a voxel and volume is preserved.
    k1 = np.clip(np.ceil((zb - oz) / vs - 0.5) - 1, -1, nz - 1).astype(np.int64)
    keep = k1 >= k0
    c, k0, k1 = c[keep], k0[keep], k1[keep]
    diff = np.zeros((nx * ny, nz + 1), dtype=np.int32)
    np.add.at(diff, (c, k0), 1)
    np.add.at(diff, (c, k1 + 1), -1)
    out[:] = (np.cumsum(diff[:, :nz], axis=1) > 0).reshape(nx, ny, nz)
    return out


def voxelize_meshes(meshes, grid, poses=None, names=None) -> np.ndarray:
    """Union of :func:`voxelize_mesh` over several meshes: (nx, ny, nz) bool.

    ``meshes``: a sequence of ``trimesh.Trimesh`` or a mapping name -> mesh; ``poses``: matching (4, 4)
    ``world_from_object`` transforms (sequence, or mapping with the same keys), identity where omitted.
    """
    if isinstance(meshes, Mapping):
        names = list(meshes.keys())
        if isinstance(poses, Mapping):
            poses = [poses.get(k) for k in names]
        meshes = list(meshes.values())
    meshes = list(meshes)
    poses = list(poses) if poses is not None else [None] * len(meshes)
    if len(poses) != len(meshes):
        raise ValueError(f"poses: {len(poses)} poses for {len(meshes)} meshes")
    names = list(names) if names is not None else [None] * len(meshes)
    out = np.zeros(_grid_of(grid).shape, dtype=bool)
    for i, (m, T, n) in enumerate(zip(meshes, poses, names)):
        out |= voxelize_mesh(m, grid, T, name=str(n) if n is not None else f"mesh[{i}]")
    return out


# --- YCB-Video ----------------------------------------------------------------------------------------------------


def ycbv_grid() -> VoxelGrid:
    """The authors' ground-truth grid: 256^3 voxels over x, y in [-0.75, 0.75] m, z in [-0.3, 1.2] m."""
    voxel = (YCBV_BOUNDS_MAX[0] - YCBV_BOUNDS_MIN[0]) / YCBV_RESOLUTION
    return VoxelGrid.from_bounds(YCBV_BOUNDS_MIN, YCBV_BOUNDS_MAX, voxel)


def ycbv_world_from_camera(rotation_translation_matrix) -> np.ndarray:
    """(4, 4) camera pose in the YCB-Video world frame: ``inverse(rotation_translation_matrix)``.

    ``rotation_translation_matrix``: the frame's (3, 4) world-to-camera transform from ``-meta.mat``.
    """
    T = _as_pose(rotation_translation_matrix, "rotation_translation_matrix")
    return invert_rigid(T, "rotation_translation_matrix")


def ycbv_world_from_object(rotation_translation_matrix, pose) -> np.ndarray:
    """(4, 4) ``inverse(rotation_translation_matrix) @ pose``: an object in the YCB-Video world frame.

    ``pose``: the object's (3, 4) object-to-camera transform from ``-meta.mat`` (``poses[:, :, i]``).
    """
    return ycbv_world_from_camera(rotation_translation_matrix) @ _as_pose(pose, "pose")


def ycbv_ground_truth(meta: Mapping, models, grid=None) -> np.ndarray:
    """Solid voxelisation of one YCB-Video frame's objects on :func:`ycbv_grid` (or ``grid``): (256, 256, 256) bool.

    ``meta``: the frame's ``-meta.mat`` as loaded by ``scipy.io.loadmat`` (``cls_indexes`` (N, 1), ``poses``
    (3, 4, N) or (3, 4) for one object, ``rotation_translation_matrix`` (3, 4)). ``models``: mapping from class
    index (1-based, as in ``classes.txt``) to a watertight ``trimesh.Trimesh`` in metres, or a sequence
    indexed by ``class index - 1``.
    """
    for key in ("cls_indexes", "poses", "rotation_translation_matrix"):
        if key not in meta:
            raise ValueError(f"meta: missing field {key!r}")
    cls = np.asarray(meta["cls_indexes"]).reshape(-1).astype(int)
    poses = np.asarray(meta["poses"], dtype=np.float64)
    if poses.ndim == 2:
        poses = poses[:, :, None]
    if poses.shape[:2] != (3, 4) or poses.shape[2] != cls.size:
        raise ValueError(f"meta: field 'poses' has shape {poses.shape}, expected (3, 4, {cls.size})")
    rt = meta["rotation_translation_matrix"]
    meshes, world, names = [], [], []
    for n, c in enumerate(cls):
        if isinstance(models, Mapping):
            m = models.get(int(c))
            if m is None:
                raise ValueError(f"models: no mesh for class index {int(c)}")
        elif isinstance(models, Sequence):
            if not 1 <= c <= len(models):
                raise ValueError(f"models: no mesh for class index {int(c)} ({len(models)} models given)")
            m = models[c - 1]
        else:
            raise TypeError("models: expected a mapping or a sequence of meshes")
        meshes.append(m)
        world.append(ycbv_world_from_object(rt, poses[:, :, n]))
        names.append(f"class {int(c)}")
    return voxelize_meshes(meshes, grid if grid is not None else ycbv_grid(), world, names)
