"""Iso-surface extraction without scikit-image: vectorised naive Surface Nets (Gibson 1998).

Marching cubes needs its 256-case tables (scikit-image, Open3D); Surface Nets needs none and gives the same
surface to within a voxel: one vertex per cell (2x2x2 block of voxel centres) that the surface crosses, placed at
the mean of the cell's linearly interpolated edge crossings, and one quad per crossed voxel edge joining the four
cells around that edge. On a closed, fully observed level set the mesh is closed and consistently wound.
"""

from __future__ import annotations

import numpy as np

# Corner offsets of a cell, index = 4a + 2b + c for offset (a, b, c).
_CORNERS = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], dtype=np.int64)
# The 12 cell edges as corner-index pairs (each pair differs along one axis).
_EDGES = [(i, j) for i in range(8) for j in range(i + 1, 8) if np.abs(_CORNERS[i] - _CORNERS[j]).sum() == 1]
# For a crossed edge along axis `a` starting at voxel p, the four cells sharing it, in the order that winds the quad
# counter-clockwise about +a (so its normal is +a): offsets added to p.
_QUAD_CELLS = {
    0: [(0, -1, -1), (0, 0, -1), (0, 0, 0), (0, -1, 0)],  # (y, z) plane, y x z = +x
    1: [(-1, 0, -1), (-1, 0, 0), (0, 0, 0), (0, 0, -1)],  # (z, x) plane, z x x = +y
    2: [(-1, -1, 0), (0, -1, 0), (0, 0, 0), (-1, 0, 0)],  # (x, y) plane, x x y = +z
}


def surface_nets(values: np.ndarray, valid: np.ndarray | None = None, level: float = 0.0):
    """Mesh the ``values == level`` surface of a voxel grid.

    Parameters
    ----------
    values : (nx, ny, nz) float, samples at voxel centres.
    valid : optional (nx, ny, nz) bool; a cell takes part only if its 8 corner samples are all valid.
    level : iso-value.

    Returns
    -------
    vertices : (V, 3) float64 in voxel-index coordinates (voxel centre ``(i, j, k)`` is the point ``(i, j, k)``).
    faces : (F, 3) int64, counter-clockwise seen from the ``values > level`` side.
    """
    values = np.asarray(values)
    if values.ndim != 3:
        raise ValueError(f"values: expected a 3-D grid, got shape {values.shape}")
    if valid is None:
        valid = np.ones(values.shape, dtype=bool)
    elif valid.shape != values.shape:
        raise ValueError(f"valid: shape {valid.shape} does not match values {values.shape}")
    empty = (np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    if min(values.shape) < 2 or not valid.any():
        return empty
    # Work inside the bounding box of the valid samples only: fused volumes are mostly unknown space.
    lo = np.array([np.flatnonzero(valid.any(axis=tuple(b for b in range(3) if b != a))).min() for a in range(3)])
    hi = np.array([np.flatnonzero(valid.any(axis=tuple(b for b in range(3) if b != a))).max() for a in range(3)]) + 1
    if np.any(hi - lo < 2):
        return empty
    box = tuple(slice(a, b) for a, b in zip(lo, hi))
    f = values[box].astype(np.float32) - np.float32(level)
    ok = valid[box]
    inside = f < 0
    nx, ny, nz = f.shape
    cshape = (nx - 1, ny - 1, nz - 1)

    def corner(arr, k):
        a, b, c = _CORNERS[k]
        return arr[a : a + nx - 1, b : b + ny - 1, c : c + nz - 1]

    all_ok = corner(ok, 0).copy()
    n_in = corner(inside, 0).astype(np.uint8)
    for k in range(1, 8):
        all_ok &= corner(ok, k)
        n_in += corner(inside, k)
    active = all_ok & (n_in > 0) & (n_in < 8)
    ci, cj, ck = np.nonzero(active)
    if ci.size == 0:
        return empty
    cell_ids = np.ravel_multi_index((ci, cj, ck), cshape)  # sorted (C order), so searchsorted is a lookup

    # One vertex per active cell: mean of its edge crossings.
    fc = np.stack([f[ci + a, cj + b, ck + c] for a, b, c in _CORNERS], axis=1)  # (n, 8)
    acc = np.zeros((ci.size, 3))
    cnt = np.zeros(ci.size)
    for i, j in _EDGES:
        cross = (fc[:, i] < 0) != (fc[:, j] < 0)
        denom = fc[:, i] - fc[:, j]
        t = np.divide(fc[:, i], denom, out=np.zeros_like(denom), where=cross)
        p = _CORNERS[i] + t[:, None] * (_CORNERS[j] - _CORNERS[i])
        acc += np.where(cross[:, None], p, 0.0)
        cnt += cross
    verts = np.stack([ci, cj, ck], axis=1) + acc / cnt[:, None] + lo

    faces = []
    for axis in range(3):
        sl0 = [slice(None)] * 3
        sl1 = [slice(None)] * 3
        sl0[axis] = slice(0, -1)
        sl1[axis] = slice(1, None)
        s0, s1 = tuple(sl0), tuple(sl1)
        crossing = (inside[s0] != inside[s1]) & ok[s0] & ok[s1]
        p = np.stack(np.nonzero(crossing), axis=1)  # edge from voxel p to p + e_axis
        if p.size == 0:
            continue
        flip = ~inside[tuple(p.T)]  # outside at p, inside at p + e_axis: the outward normal is -axis
        quad = []
        keep = np.ones(len(p), dtype=bool)
        for off in _QUAD_CELLS[axis]:
            c = p + np.asarray(off)
            inb = np.all((c >= 0) & (c < np.asarray(cshape)), axis=1)
            cid = np.ravel_multi_index(tuple(np.clip(c, 0, np.asarray(cshape) - 1).T), cshape)
            pos = np.minimum(np.searchsorted(cell_ids, cid), cell_ids.size - 1)
            keep &= inb & (cell_ids[pos] == cid)
            quad.append(pos)
        q = np.stack(quad, axis=1)[keep]
        flip = flip[keep]
        q[flip] = q[flip][:, ::-1]
        faces.append(np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]]))
    faces = np.concatenate(faces) if faces else np.zeros((0, 3), dtype=np.int64)
    return verts, faces.astype(np.int64)
