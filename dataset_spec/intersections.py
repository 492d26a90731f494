"""Ray and axis-aligned box: the one slab test (the procedural rooms' boxes and the fuser's analytic boxes).

A ray ``o + t d`` meets the box ``[lo, hi]`` on the parameter interval where it lies between both planes of
every axis: entry ``t_near = max_k min(t_lo[k], t_hi[k])``, exit ``t_far = min_k max(t_lo[k], t_hi[k])`` with
``t_lo[k] = (lo[k] - o[k]) / d[k]`` (likewise ``t_hi``); the ray hits where ``t_near <= t_far``. A direction
parallel to an axis gives ``+-inf`` there (no constraint, or a miss when ``o`` lies outside that slab), and
``0 * inf`` (a ray in a slab's plane) gives NaN, handled as ``nan`` says.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np


def ray_box_interval(origin: Sequence[float], lo: Sequence[float], hi: Sequence[float], *,
                     inv_direction: Sequence[np.ndarray] | None = None,
                     direction: Sequence[np.ndarray] | None = None,
                     nan: str = "miss") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Entry and exit ray parameters of rays through one axis-aligned box, and the axis of the entry face.

    The arithmetic is exactly ``(lo[k] - origin[k]) * inv_direction[k]`` (or ``/ direction[k]``) per axis in the
    callers' dtype, then min / max in axis order, so the results are bit for bit those of the loops this replaces.

    Parameters
    ----------
    origin : (3,) float
        Ray origin, in the box's frame and units (metres).
    lo, hi : (3,) float
        The box's low and high corners.
    inv_direction : (3, ...) float, optional
        ``1 / d`` per axis (``+-inf`` where ``d`` is 0), indexed by axis first: ``inv_direction[k]`` is an array
        of any shape (N rays, or a 2-D block of pixels). Rays whose directions are reused over many boxes pass
        this.
    direction : (3, ...) float, optional
        ``d`` per axis, if ``inv_direction`` is not given: the parameters are divided by it.
    nan : ``"miss"`` or ``"skip"``
        A NaN plane parameter makes the ray miss (``"miss"``: NaN propagates into ``t_near``/``t_far``, and every
        comparison with it is false), or leaves that axis out of the interval (``"skip"``: like ``np.nanmax``).

    Returns
    -------
    t_near, t_far : float arrays of ``inv_direction[k]``'s shape
        Entry and exit parameters (planar metres for rays with unit camera-z); the ray hits the box where
        ``t_near <= t_far`` (the caller decides whether entries behind the origin count).
    axis : int32 array of the same shape
        The axis (0, 1, 2) whose slab gives ``t_near``: the normal axis of the face the ray enters through (the
        lowest axis on ties; with ``nan="skip"``, unspecified for a ray with a NaN parameter).
    """
    if (inv_direction is None) == (direction is None):
        raise ValueError("ray_box_interval: give exactly one of inv_direction and direction")
    if nan not in ("miss", "skip"):
        raise ValueError(f"ray_box_interval: nan must be 'miss' or 'skip', got {nan!r}")
    lower, upper = (np.maximum, np.minimum) if nan == "miss" else (np.fmax, np.fmin)
    t_near = t_far = axis = None
    for k in range(3):
        with np.errstate(divide="ignore", invalid="ignore"):  # see the module docstring: inf and NaN are handled
            if inv_direction is not None:
                t1, t2 = (lo[k] - origin[k]) * inv_direction[k], (hi[k] - origin[k]) * inv_direction[k]
            else:
                t1, t2 = (lo[k] - origin[k]) / direction[k], (hi[k] - origin[k]) / direction[k]
        tn, tf = np.minimum(t1, t2), np.maximum(t1, t2)
        if t_near is None:
            t_near, t_far, axis = tn, tf, np.zeros(tn.shape, np.int32)
        else:
            axis = np.where(tn > t_near, k, axis)
            t_near, t_far = lower(t_near, tn), upper(t_far, tf)
    return t_near, t_far, axis
