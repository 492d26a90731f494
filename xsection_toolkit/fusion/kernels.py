"""Compiled CPU kernels of the per-voxel update (numba): the rule of :mod:`xsection_toolkit.fusion.volume`, block by block.

Per frame, :func:`pyramid_tiles` and :func:`pyramid_levels` reduce the per-pixel update limits into max mip
pyramids (4x4-pixel tiles and up). :func:`fuse_blocks` then visits the 8^3-voxel blocks of the grid and classifies
each from its 8 corners: outside the frustum's side planes or behind every update limit of the pyramid tiles that
cover its projection (skipped), in front of every surface band (``phi = +1`` on every voxel, written without
projecting), inside a thickness interior (``phi = -1``; with solid intervals, the first one's), or mixed. Only mixed blocks (near surfaces, silhouettes,
the image's edges and the camera plane) run the exact per-voxel rule (float64 projection, nearest pixel). The
classification is conservative, so the volume is the per-voxel rule on every voxel. Solid intervals
(``intervals_m``) reuse the same pyramid: their first entry is the depth, the first exit bounds the interior
class, and the last interval's exit (or entry, if it has no back) sets the update limit and the carve class.

The kernels release the GIL: :class:`~xsection_toolkit.fusion.engine.NumbaEngine` (what
:meth:`TSDFVolume.integrate` dispatches to) gives each worker thread an interleaved share of the
block rows along x (shares touch disjoint voxels). numba's own ``parallel=True`` is not used, because the only
threading layer of its PyPI wheels (``workqueue``) aborts the process when two Python threads run parallel code
at once, and volumes may be fused from several threads.

Compiled on first use and cached next to this file (``cache=True``); where that folder is read-only numba uses
its user cache (``NUMBA_CACHE_DIR``).
"""

from __future__ import annotations

import math

import numpy as np

try:  # numba is a required dependency; the guard only lets the rest of the fuser (grid, ground truth, metrics)
    # import where it is missing: building a TSDFVolume there raises ImportError
    import numba
except ImportError:  # pragma: no cover - exercised only where numba is missing
    numba = None

__all__ = ["available", "pyramid_shape", "pyramid_tiles", "pyramid_levels", "fuse_blocks", "BLOCK", "CHANNELS",
           "FIRST_LEVEL", "NEAR"]

BLOCK = 8  # voxels per block edge
_BLOCK_SHIFT = 3  # log2(BLOCK): voxel n of a block is (n >> 6, (n >> 3) & 7, n & 7)
FIRST_LEVEL = 2  # finest pyramid level: 4x4-pixel tiles
NEAR = 1e-3  # metres: blocks reaching this close to the camera plane take the per-voxel path
# Pyramid channels, each the maximum over a tile (minima are stored negated, so one reduction serves all):
# farthest updated z (-inf where invalid), depth (-inf where invalid), back surface + tau (+inf on a pixel
# without thickness), -depth (+inf where invalid), -(back surface - tau) (+inf on a pixel without thickness).
_LIMIT, _DMAX, _BMAX, _NDMIN, _NBMIN = 0, 1, 2, 3, 4
CHANNELS = 5


def available() -> bool:
    """True when numba imports (the compiled kernels can run)."""
    return numba is not None


def pyramid_shape(H, W):
    """``offsets``, ``widths``, ``heights`` (levels,) int64 of the pyramid of an (H, W) image: level
    ``FIRST_LEVEL + l`` has ``heights[l] x widths[l]`` tiles starting at row ``offsets[l]`` of the table; sizes
    halve (rounding up) down to a single tile."""
    T = 1 << FIRST_LEVEL
    h, w = -(-H // T), -(-W // T)
    offsets, widths, heights = [0], [w], [h]
    while h > 1 or w > 1:
        offsets.append(offsets[-1] + h * w)
        h, w = -(-h // 2), -(-w // 2)
        widths.append(w)
        heights.append(h)
    return (np.array(offsets, np.int64), np.array(widths, np.int64), np.array(heights, np.int64))


def _put_pixel(col, x, valid, d, b_first, has_first, e_last, b_last, has_last, tau, carve):
    """Fold one pixel into the tile-row column maxima ``col`` (CHANNELS, n) at column ``x``.

    ``d``: the first entry (depth); ``b_first``: the first exit (valid only where ``has_first``); ``e_last``,
    ``b_last``: entry and exit of the ray's last interval (``has_last``: that interval has a back surface).
    """
    inf = np.inf
    limit = (inf if carve else b_last + tau) if has_last else e_last + tau
    col[_LIMIT, x] = max(col[_LIMIT, x], limit if valid else -inf)
    col[_DMAX, x] = max(col[_DMAX, x], d if valid else -inf)
    col[_BMAX, x] = max(col[_BMAX, x], b_last + tau if has_last else inf)
    col[_NDMIN, x] = max(col[_NDMIN, x], -d if valid else inf)
    col[_NBMIN, x] = max(col[_NBMIN, x], tau - b_first if has_first else inf)


def _pyramid_tiles(table, w0, ty0, ty1, ty_step, depth, thick, mask, ivals, tau, carve):
    """Fill the rows ``ty`` in ``range(ty0, ty1, ty_step)`` of the finest level of ``table`` (n, 5) float64.

    ``depth``: (H, W) float32 metres, 0 = no measurement; ``thick``: (H, W) float32 metres or (0, 0) for none;
    ``mask``: (H, W) bool or (0, 0) for all pixels; ``ivals``: (H, W, L, 2) float32 solid intervals (checked by
    the volume; ``depth`` is then their first entry) or (0, 0, 1, 2) for none; ``tau``: truncation (metres);
    ``carve``: no limit behind the last back surface.
    """
    H, W = depth.shape
    has_thick = thick.shape[0] > 0
    has_iv = ivals.shape[0] > 0
    n_iv = ivals.shape[2]
    has_mask = mask.shape[0] > 0
    inf = np.inf
    T = 1 << FIRST_LEVEL
    # Column maxima over a tile row's pixel rows first (a branch-free pass the compiler vectorises), then the
    # maxima of T consecutive columns; the padding columns stay -inf (neutral). The interval route loops over
    # the pixel's intervals, so it has its own pass and leaves the thickness pass as it was.
    col = np.empty((CHANNELS, w0 * T))
    for ty in range(ty0, ty1, ty_step):
        col[:] = -inf
        for y in range(ty * T, min(ty * T + T, H)):
            if has_iv:
                for x in range(W):
                    d = np.float64(depth[y, x])
                    valid = d > 0.0
                    if has_mask:
                        valid &= mask[y, x]
                    b_first = np.float64(ivals[y, x, 0, 1])
                    e_last, b_last = d, b_first
                    for k in range(1, n_iv):
                        e = np.float64(ivals[y, x, k, 0])
                        if e <= 0.0:
                            break
                        e_last, b_last = e, np.float64(ivals[y, x, k, 1])
                    _put_pixel(col, x, valid, d, b_first, valid & (b_first > d), e_last, b_last,
                               valid & (b_last > e_last), tau, carve)
                continue
            for x in range(W):
                d = np.float64(depth[y, x])
                t = np.float64(thick[y, x]) if has_thick else 0.0
                valid = d > 0.0
                if has_mask:
                    valid &= mask[y, x]
                has_back = valid & (t > 0.0)
                _put_pixel(col, x, valid, d, d + t, has_back, d, d + t, has_back, tau, carve)
        for tx in range(w0):
            c = ty * w0 + tx
            for ch in range(CHANNELS):
                m = col[ch, tx * T]
                for x in range(tx * T + 1, tx * T + T):
                    m = max(m, col[ch, x])
                table[c, ch] = m


def _pyramid_levels(table, offsets, widths, heights):
    """Reduce each level of ``table`` into the next (2x2 tiles); returns the farthest z any pixel updates."""
    for lv in range(1, len(offsets)):
        src, dst = offsets[lv - 1], offsets[lv]
        sw, sh, w = widths[lv - 1], heights[lv - 1], widths[lv]
        for c in range(dst, dst + heights[lv] * w):
            for ch in range(CHANNELS):
                table[c, ch] = -np.inf
        for y in range(sh):
            row = dst + (y >> 1) * w
            for x in range(sw):
                c, s = row + (x >> 1), src + y * sw + x
                for ch in range(CHANNELS):
                    table[c, ch] = max(table[c, ch], table[s, ch])
    return table[offsets[len(offsets) - 1], _LIMIT]


def _rect_level(u0, u1, v0, v1, offsets):
    """Pyramid level (index into ``offsets``) for the inclusive pixel rectangle ``[u0, u1] x [v0, v1]``: the finest
    whose tiles are at least a quarter of its span, so that at most 5 x 5 tiles cover it."""
    span = max(u1 - u0, v1 - v0)
    k = FIRST_LEVEL
    while (4 << k) <= span:
        k += 1
    return min(k - FIRST_LEVEL, len(offsets) - 1)


def _rect_max(table, ch, lv, u0, u1, v0, v1, offsets, widths):
    """Maximum of channel ``ch`` over the tiles of level ``lv`` that cover ``[u0, u1] x [v0, v1]`` (a bound of
    the per-pixel values there)."""
    k = lv + FIRST_LEVEL
    off, wid = offsets[lv], widths[lv]
    out = -np.inf
    for ty in range(v0 >> k, (v1 >> k) + 1):
        row = off + ty * wid
        for tx in range(u0 >> k, (u1 >> k) + 1):
            out = max(out, table[row + tx, ch])
    return out


def _fuse_block(S, Wt, i0, j0, k0, shape, ox, oy, oz, steps, fx, fy, cx, cy, depth, thick, mask, ivals, tau, wn,
                carve, zbuf, pbuf):
    """The exact per-voxel rule on the block of BLOCK^3 voxels from ``(i0, j0, k0)`` (those inside ``shape``), whose
    first voxel centre is at camera coordinates ``(ox, oy, oz)``; returns the count updated.

    Two passes: the projection of every voxel to its pixel (branch-free, so the compiler vectorises it) into
    ``zbuf`` / ``pbuf`` (BLOCK^3 float64 / int64 scratch), then the depth tests and updates voxel by voxel.
    """
    H, W = depth.shape
    has_thick = thick.shape[0] > 0
    has_iv = ivals.shape[0] > 0
    n_iv = ivals.shape[2]
    has_mask = mask.shape[0] > 0
    inv_tau = 1.0 / tau
    wn32 = np.float32(wn)
    ax, ay = cx + 0.5, cy + 0.5  # nearest pixel: column floor(u + 0.5)
    sh, low = _BLOCK_SHIFT, BLOCK - 1
    ni, nj, nk = shape[0] - i0, shape[1] - j0, shape[2] - k0
    for n in range(BLOCK**3):
        li, lj, lk = n >> (2 * sh), (n >> sh) & low, n & low
        x = ox + li * steps[0, 0] + lj * steps[0, 1] + lk * steps[0, 2]
        y = oy + li * steps[1, 0] + lj * steps[1, 1] + lk * steps[1, 2]
        z = oz + li * steps[2, 0] + lj * steps[2, 1] + lk * steps[2, 2]
        iz = 1.0 / z
        u = fx * x * iz + ax
        v = fy * y * iz + ay
        ok = (z > 0.0) & (u >= 0.0) & (u < W) & (v >= 0.0) & (v < H) & (li < ni) & (lj < nj) & (lk < nk)
        # Converting NaN or inf to an integer is undefined: select 0 first.
        pbuf[n] = np.int64(v if ok else 0.0) * W + np.int64(u if ok else 0.0) if ok else -1
        zbuf[n] = z
    dflat, tflat, mflat = depth.reshape(-1), thick.reshape(-1), mask.reshape(-1)
    ivflat = ivals.reshape(ivals.shape[0] * ivals.shape[1], n_iv, 2)
    count = 0
    for n in range(BLOCK**3):
        p = pbuf[n]
        if p < 0:
            continue
        d = np.float64(dflat[p])
        if d <= 0.0 or (has_mask and not mflat[p]):
            continue
        z = zbuf[n]
        if has_iv:
            # The union of the intervals: each one's profile max(front ramp, back ramp) (a front ramp only for a
            # zero-length last interval), their minimum, clipped; the thickness rule below for L = 1.
            phi = np.inf
            e_last, b_last = d, d
            for m in range(n_iv):
                e = np.float64(ivflat[p, m, 0])
                if e <= 0.0:
                    break
                b = np.float64(ivflat[p, m, 1])
                a = (e - z) * inv_tau
                if b > e:
                    a = max(a, (z - b) * inv_tau)
                phi = min(phi, a)
                e_last, b_last = e, b
            if b_last > e_last:
                if not carve and z > b_last + tau:
                    continue
            elif z > e_last + tau:
                continue
            phi = min(1.0, max(-1.0, phi))
            i, j, k = i0 + (n >> (2 * sh)), j0 + ((n >> sh) & low), k0 + (n & low)
            S[i, j, k] += np.float32(wn * phi)
            Wt[i, j, k] += wn32
            count += 1
            continue
        t = np.float64(tflat[p]) if has_thick else 0.0
        phi = min(1.0, max(-1.0, (d - z) * inv_tau))
        if t > 0.0:
            if not carve and z > d + t + tau:
                continue
            phi = max(phi, min(1.0, max(-1.0, (z - (d + t)) * inv_tau)))
        elif z > d + tau:
            continue
        i, j, k = i0 + (n >> (2 * sh)), j0 + ((n >> sh) & low), k0 + (n & low)
        S[i, j, k] += np.float32(wn * phi)
        Wt[i, j, k] += wn32
        count += 1
    return count


def _fill(S, Wt, i0, i1, j0, j1, k0, k1, add, wn):
    """Add ``add`` to ``S`` and ``wn`` to ``Wt`` on the voxels ``[i0, i1) x [j0, j1) x [k0, k1)``."""
    for i in range(i0, i1):
        for j in range(j0, j1):
            for k in range(k0, k1):
                S[i, j, k] += add
                Wt[i, j, k] += wn
    return (i1 - i0) * (j1 - j0) * (k1 - k0)


def _corners(steps, S):
    """(8, 3) camera-frame offsets of the corner voxel centres of an S^3 cell from its first voxel centre."""
    corner = np.empty((8, 3), np.float64)
    e = S - 1.0
    for n in range(8):
        a, b, c = (n >> 2) & 1, (n >> 1) & 1, n & 1
        for r in range(3):
            corner[n, r] = e * (a * steps[r, 0] + b * steps[r, 1] + c * steps[r, 2])
    return corner


def _classify(ox, oy, oz, corner, W, H, fx, fy, cx, cy, tau, has_thick, carve, table, offsets, widths, z_top):
    """Label of the cell whose first voxel centre is at camera coordinates ``(ox, oy, oz)`` and whose corners are
    ``corner`` (see :func:`_corners`): 0 skip, 1 ``phi = +1`` everywhere, 2 ``phi = -1`` everywhere, 3 mixed (or
    reaching past the image's edge or the camera plane)."""
    zmin, zmax = np.inf, -np.inf
    for n in range(8):
        zc = oz + corner[n, 2]
        zmin = min(zmin, zc)
        zmax = max(zmax, zc)
    if zmax <= 0.0 or zmin > z_top:
        return 0
    # The frustum's side planes, widened by a pixel (linear, so a cell with every corner outside one of them
    # lies outside it, whatever its depth).
    ou0, ou1, ov0, ov1 = False, False, False, False
    for n in range(8):
        x, y, z = ox + corner[n, 0], oy + corner[n, 1], oz + corner[n, 2]
        ou0 |= fx * x + (cx + 1.5) * z >= 0.0
        ou1 |= (W + 0.5 - cx) * z - fx * x >= 0.0
        ov0 |= fy * y + (cy + 1.5) * z >= 0.0
        ov1 |= (H + 0.5 - cy) * z - fy * y >= 0.0
    if not (ou0 and ou1 and ov0 and ov1):
        return 0
    if zmin <= NEAR:
        return 3
    umin, umax, vmin, vmax = np.inf, -np.inf, np.inf, -np.inf
    for n in range(8):
        iz = 1.0 / (oz + corner[n, 2])
        u = fx * (ox + corner[n, 0]) * iz + cx
        v = fy * (oy + corner[n, 1]) * iz + cy
        umin, umax = min(umin, u), max(umax, u)
        vmin, vmax = min(vmin, v), max(vmax, v)
    # Nearest-pixel rounding is monotone, so the rounded corner extremes bound every voxel's pixel; one more
    # pixel on each side absorbs rounding.
    u0 = math.floor(umin + 0.5) - 1
    u1 = math.floor(umax + 0.5) + 1
    v0 = math.floor(vmin + 0.5) - 1
    v1 = math.floor(vmax + 0.5) + 1
    if u1 < 0 or u0 > W - 1 or v1 < 0 or v0 > H - 1:
        return 0
    a0, a1, b0, b1 = max(int(u0), 0), min(int(u1), W - 1), max(int(v0), 0), min(int(v1), H - 1)
    lv = _rect_level(a0, a1, b0, b1, offsets)
    if zmin > _rect_max(table, _LIMIT, lv, a0, a1, b0, b1, offsets, widths):
        return 0
    if not (u0 >= 0 and u1 <= W - 1 and v0 >= 0 and v1 <= H - 1):
        return 3  # part of the cell projects outside the image
    if zmax <= -_rect_max(table, _NDMIN, lv, a0, a1, b0, b1, offsets, widths) - tau:
        return 1
    if has_thick:
        if (zmin >= _rect_max(table, _DMAX, lv, a0, a1, b0, b1, offsets, widths) + tau
                and zmax <= -_rect_max(table, _NBMIN, lv, a0, a1, b0, b1, offsets, widths)):
            return 2
        if carve and zmin >= _rect_max(table, _BMAX, lv, a0, a1, b0, b1, offsets, widths):
            return 1
    return 3


def _fuse_blocks(S, Wt, b0, b1, b_step, shape, c0, steps, fx, fy, cx, cy, depth, thick, mask, ivals, tau, wn,
                 carve, table, offsets, widths, z_top):
    """Update the blocks ``bi`` in ``range(b0, b1, b_step)`` along x (all blocks along y and z) for one frame.

    - ``S``, ``Wt``: (px, py, pz) float32 padded storage of ``sum(w phi)`` and ``sum(w)``, updated in place;
      ``shape``: (3,) int64 grid shape ``(nx, ny, nz)`` (the padding is never touched).
    - ``c0``: (3,) float64 camera coordinates of voxel (0, 0, 0)'s centre; ``steps``: (3, 3) float64, column ``a``
      the camera-frame displacement of one voxel along world axis ``a`` (metres).
    - ``fx, fy, cx, cy``: intrinsics (pixels, integer pixel centres); ``depth``, ``thick``, ``mask``, ``ivals``,
      ``tau``, ``carve``: as for :func:`pyramid_tiles`; ``table``, ``offsets``, ``widths``, ``z_top``: the pyramid;
      ``wn``: the frame weight.
    - Returns (3,) int64: voxels updated, blocks updated uniformly, blocks projected voxel by voxel.
    """
    H, W = depth.shape
    has_thick = thick.shape[0] > 0 or ivals.shape[0] > 0  # both have interiors and back surfaces
    nx, ny, nz = shape[0], shape[1], shape[2]
    B = BLOCK
    block_corner = _corners(steps, B)
    plus, minus, wn32 = np.float32(wn), np.float32(-wn), np.float32(wn)
    out = np.zeros(3, np.int64)
    zbuf, pbuf = np.empty(B**3), np.empty(B**3, np.int64)
    for bi in range(b0, b1, b_step):
        for bj in range((ny + B - 1) // B):
            for bk in range((nz + B - 1) // B):
                i0, j0, k0 = bi * B, bj * B, bk * B
                ox = c0[0] + i0 * steps[0, 0] + j0 * steps[0, 1] + k0 * steps[0, 2]
                oy = c0[1] + i0 * steps[1, 0] + j0 * steps[1, 1] + k0 * steps[1, 2]
                oz = c0[2] + i0 * steps[2, 0] + j0 * steps[2, 1] + k0 * steps[2, 2]
                label = _classify(ox, oy, oz, block_corner, W, H, fx, fy, cx, cy, tau, has_thick, carve, table, offsets,
                                  widths, z_top)
                if label == 0:
                    continue
                if label == 1 or label == 2:
                    out[0] += _fill(S, Wt, i0, min(i0 + B, nx), j0, min(j0 + B, ny), k0, min(k0 + B, nz),
                                    plus if label == 1 else minus, wn32)
                    out[1] += 1
                    continue
                out[2] += 1
                out[0] += _fuse_block(S, Wt, i0, j0, k0, shape, ox, oy, oz, steps, fx, fy, cx, cy, depth,
                                      thick, mask, ivals, tau, wn, carve, zbuf, pbuf)
    return out


if numba is not None:
    # Helpers are inlined into the kernels: a numba call passing arrays pays reference counting per array,
    # which costs more than a small cell's work.
    # error_model="numpy": float division by zero gives inf instead of a Python exception check in every loop.
    _inline = numba.njit(nogil=True, cache=True, error_model="numpy", inline="always")
    _jit = numba.njit(nogil=True, cache=True, error_model="numpy")
    _rect_level = _inline(_rect_level)
    _rect_max = _inline(_rect_max)
    _fuse_block = _inline(_fuse_block)
    _fill = _inline(_fill)
    _put_pixel = _inline(_put_pixel)
    _corners = _jit(_corners)
    _classify = _inline(_classify)
    pyramid_tiles = _jit(_pyramid_tiles)
    pyramid_levels = _jit(_pyramid_levels)
    fuse_blocks = _jit(_fuse_blocks)
else:  # pragma: no cover
    pyramid_tiles = pyramid_levels = fuse_blocks = None
