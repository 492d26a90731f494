"""Depth-sensor error models applied to a composited depth map (config ``sensor``).

Each model turns exact depth into depth as one kind of sensor reports it, from its published error model:

- ``none``: depth untouched (the default; ``compose.depth_noise_m`` / ``hole_fraction`` work as before).
- ``gaussian``: N(0, sigma_1m z^2) noise, the compositing step's own z^2 model.
- ``kinect_v1``: structured light. Lateral jitter, axial noise, depth from 1/8-px quantised disparity,
  projector shadows, dropout at depth edges.
- ``d435``: active stereo. Disparity noise of a sub-pixel RMS, occlusion from the second imager, the invalid
  band on the image's left edge, the disparity search range.
- ``azure_kinect``: time of flight. Small noise, flying pixels mixed between the two depths at edges,
  the depth mode's operating range.

All of them are pure functions of the depth, a ``numpy.random.Generator`` and the parameters, so a sample's
seed gives the same depth every time. ``synthetic`` marks the pixels whose depth is exact (a rendered object,
a procedural room): only those get noise; a real background frame (NYU, a folder) keeps its own sensor's
noise and holes, and gets only what the object adds to it (the shadow it casts, flying pixels at its edge).
Depth 0 means no depth, in and out.
"""

from __future__ import annotations

import copy

import numpy as np
from scipy import ndimage

#: Each model's parameters and their defaults (``dataset_spec/config.schema.json``, section ``sensor``).
MODELS: dict[str, dict] = {
    "none": {},
    "gaussian": {"sigma_1m_m": 0.002, "edge_dropout": 0.0, "edge_step": 0.03},
    "kinect_v1": {"focal_px": 580.0, "baseline_m": 0.075, "subpixel_px": 0.125, "sigma_m": 0.0012,
                  "sigma_quad_m": 0.0019, "sigma_origin_m": 0.4, "lateral_px": 0.8, "edge_dropout": 0.5,
                  "edge_step": 0.03, "range_m": [0.4, 5.0]},
    "d435": {"baseline_m": 0.05, "subpixel_px": 0.08, "max_disparity_px": 126.0, "max_range_m": 10.0},
    "azure_kinect": {"sigma_m": 0.001, "sigma_fraction": 0.001, "flying_fraction": 0.5, "edge_step": 0.03,
                     "range_m": [0.25, 2.88]},
}


def params(section: dict | None) -> dict:
    """The ``sensor`` config section with its model's defaults filled in: ``{"model": name, **parameters}``.

    ``None`` or a section without ``model`` is ``{"model": "none"}``. An unknown model or a parameter the
    model does not take is a ``ValueError`` naming it.
    """
    section = dict(section or {})
    model = section.pop("model", "none")
    if model not in MODELS:
        raise ValueError(f"sensor.model: unknown model {model!r}; one of {', '.join(MODELS)}")
    unknown = sorted(set(section) - set(MODELS[model]))
    if unknown:
        raise ValueError(f"sensor: model {model!r} takes no parameter {', '.join(map(repr, unknown))}; "
                         f"its parameters: {', '.join(MODELS[model]) or 'none'}")
    return {"model": model, **copy.deepcopy(MODELS[model]), **section}


def apply(depth_m: np.ndarray, rng: np.random.Generator, K: np.ndarray, section: dict | None,
          synthetic: np.ndarray | None = None, x_offset: int = 0) -> np.ndarray:
    """``depth_m`` as the configured sensor reports it.

    Parameters
    ----------
    depth_m : (H, W) float32, metres, 0 = no depth
    rng : the sample's generator (its draws are the only randomness)
    K : (3, 3) float64 intrinsics of the full frame (``fx`` sets shadow and stereo widths in pixels)
    section : the config's ``sensor`` section (:func:`params` fills its defaults)
    synthetic : (H, W) bool, pixels of exact depth, or None for all of them
    x_offset : int, column of ``depth_m``'s first column in the full frame (a background window's x0)

    Returns
    -------
    (H, W) float32, metres, 0 = no depth; ``depth_m`` itself is not changed.
    """
    p = params(section)
    model = p.pop("model")
    depth = np.asarray(depth_m, np.float32)
    if model == "none":
        return depth.copy()
    synthetic = np.ones(depth.shape, bool) if synthetic is None else np.asarray(synthetic, bool)
    if model == "gaussian":
        return gaussian(depth, rng, synthetic, **p)
    if model == "kinect_v1":
        return kinect_v1(depth, rng, float(K[0, 0]), synthetic, **p)
    if model == "d435":
        return d435(depth, rng, float(K[0, 0]), synthetic, x_offset, **p)
    return azure_kinect(depth, rng, synthetic, **p)


def gaussian(depth_m: np.ndarray, rng: np.random.Generator, synthetic: np.ndarray, sigma_1m_m: float = 0.002,
             edge_dropout: float = 0.0, edge_step: float = 0.03) -> np.ndarray:
    """Axial noise N(0, sigma_1m_m z^2), the form of the structured-light depth resolution of Khoshelham and
    Elberink, "Accuracy and resolution of Kinect depth data for indoor mapping applications", Sensors 12(2),
    2012 (sigma_z proportional to z^2), which ``compose.corrupt_depth`` applies too; optionally a fraction
    ``edge_dropout`` of pixels at depth edges loses depth.

    depth_m : (H, W) float32 m; synthetic : (H, W) bool. Returns (H, W) float32 m.
    """
    out = depth_m.astype(np.float64)
    noisy = synthetic & (out > 0)
    z = out[noisy]
    out[noisy] = z + rng.standard_normal(z.size) * sigma_1m_m * z ** 2
    if edge_dropout > 0:
        out[edges(depth_m, synthetic, edge_step) & (rng.random(out.shape) < edge_dropout)] = 0.0
    return np.maximum(out, 0.0).astype(np.float32)


def kinect_v1(depth_m: np.ndarray, rng: np.random.Generator, fx: float, synthetic: np.ndarray,
              focal_px: float = 580.0, baseline_m: float = 0.075, subpixel_px: float = 0.125,
              sigma_m: float = 0.0012, sigma_quad_m: float = 0.0019, sigma_origin_m: float = 0.4,
              lateral_px: float = 0.8, edge_dropout: float = 0.5, edge_step: float = 0.03,
              range_m=(0.4, 5.0)) -> np.ndarray:
    """Kinect v1 (structured light).

    Noise model of Nguyen, Izadi and Lovell, "Modeling Kinect sensor noise for improved 3D reconstruction and
    tracking", 3DIMPVT 2012: axial sigma_z(z) = sigma_m + sigma_quad_m (z - sigma_origin_m)^2 m
    (0.0012 + 0.0019 (z - 0.4)^2 for surfaces at 10-60 deg) and lateral sigma ~0.8 px (its small-angle term),
    here a per-pixel displacement of where depth is sampled, rounded to whole pixels. Depth comes from
    disparity d = focal_px baseline_m / z quantised to ``subpixel_px`` (1/8 px), so its levels lie
    z^2 subpixel_px / (focal_px baseline_m) apart (Khoshelham and Elberink, Sensors 12(2), 2012). Nguyen et
    al.'s sigma_z is what the sensor outputs, quantisation included, so the noise added before quantising is
    sqrt(sigma_z^2 - step^2 / 12) (Sheppard's correction: rounding to a step adds step^2 / 12 of variance).

    The projector sits ``baseline_m`` along +x: a pixel whose line of sight from it is blocked by a nearer
    surface gets no depth (:func:`occluded_from`, a band left of near edges, ``fx`` baseline (1/z_near -
    1/z_far) px wide); so do a fraction ``edge_dropout`` of the pixels at depth edges and depth outside
    ``range_m`` (0.4 m: where the axial fit starts; 5 m: procedural rooms' own limit).

    depth_m : (H, W) float32 m; fx : float px, the image's focal length (shadow widths); focal_px : the IR
    camera's own (quantisation); synthetic : (H, W) bool. Returns (H, W) float32 m.
    """
    depth = depth_m
    if lateral_px > 0:
        depth, synthetic = _lateral(depth_m, rng, synthetic, lateral_px)
    shadow = occluded_from(depth, fx * baseline_m, synthetic)
    edge = edges(depth, synthetic, edge_step)
    out = depth.astype(np.float64)
    noisy = synthetic & (out > 0)
    z = out[noisy]
    fb = focal_px * baseline_m
    step = z ** 2 * subpixel_px / fb
    sigma = sigma_m + sigma_quad_m * (z - sigma_origin_m) ** 2
    z = z + rng.standard_normal(z.size) * np.sqrt(np.maximum(sigma ** 2 - step ** 2 / 12, 0.0))
    disparity = np.round(fb / np.maximum(z, 1e-6) / subpixel_px) * subpixel_px
    out[noisy] = np.where(disparity > 0, fb / np.maximum(disparity, subpixel_px), 0.0)
    lo, hi = range_m
    out[noisy & ((depth < lo) | (depth > hi))] = 0.0
    out[shadow] = 0.0
    if edge_dropout > 0:
        out[edge & (rng.random(out.shape) < edge_dropout)] = 0.0
    return out.astype(np.float32)


def d435(depth_m: np.ndarray, rng: np.random.Generator, fx: float, synthetic: np.ndarray, x_offset: int = 0,
         baseline_m: float = 0.05, subpixel_px: float = 0.08, max_disparity_px: float = 126.0,
         max_range_m: float = 10.0) -> np.ndarray:
    """Intel RealSense D435 (active stereo), after Intel's D4xx white paper (Grunnet-Jepsen, Sweetser and
    Woodfill, "Best-Known-Methods for Tuning Intel RealSense D400 Depth Cameras for Best Performance").

    Disparity d = fx baseline_m / z gets N(0, subpixel_px) noise (0.08 px), so the depth RMS error is
    z^2 subpixel_px / (fx baseline_m) to first order (3.1 mm at 1 m, 12 mm at 2 m with NYU's fx = 519 px).
    The depth is the left imager's, the right one sits ``baseline_m`` along +x: pixels it cannot see get no
    depth (:func:`occluded_from`: a band left of near edges), nor do pixels whose match would lie left of its
    image (the invalid band on the left edge, fx baseline_m / z px wide), nor depth nearer than the disparity
    search range allows (d > ``max_disparity_px``) or beyond ``max_range_m``. Dark or textureless surfaces
    are not modelled: the projector's pattern gives most of them texture.

    depth_m : (H, W) float32 m; fx : float px; synthetic : (H, W) bool; x_offset : int px, ``depth_m``'s first
    column in the full frame. Returns (H, W) float32 m.
    """
    fb = fx * baseline_m
    shadow = occluded_from(depth_m, fb, synthetic)
    out = depth_m.astype(np.float64)
    noisy = synthetic & (out > 0)
    z = out[noisy]
    d = fb / z + rng.standard_normal(z.size) * subpixel_px
    out[noisy] = np.where(d > 0, fb / np.maximum(d, 1e-9), 0.0)
    columns = np.arange(depth_m.shape[1], dtype=np.float64)[None, :] + x_offset
    clean = np.where(depth_m > 0, depth_m, np.inf).astype(np.float64)
    unmatched = (columns - fb / clean < -0.5) | (fb / clean > max_disparity_px) | (depth_m > max_range_m)
    out[noisy & unmatched] = 0.0
    out[shadow] = 0.0
    return out.astype(np.float32)


def azure_kinect(depth_m: np.ndarray, rng: np.random.Generator, synthetic: np.ndarray, sigma_m: float = 0.001,
                 sigma_fraction: float = 0.001, flying_fraction: float = 0.5, edge_step: float = 0.03,
                 range_m=(0.25, 2.88)) -> np.ndarray:
    """Azure Kinect (time of flight), after Microsoft's Azure Kinect DK hardware specification.

    Random error N(0, sigma_m + sigma_fraction z) (1 mm + 0.1 % of distance by default, within the
    specification's random-error bound of 17 mm std); no shadows (the illuminator is next to the lens). A
    fraction ``flying_fraction`` of the pixels at depth edges, whose footprint straddles both surfaces, report
    a mix of the two returns: near + w (far - near), w ~ U(0, 1), near and far the 3x3 neighbourhood's least
    and greatest depth (flying pixels, multipath). Depth outside ``range_m`` is missing (default the WFOV 2x2
    binned mode's 0.25-2.88 m, the one whose range covers tabletop distances).

    depth_m : (H, W) float32 m; synthetic : (H, W) bool. Returns (H, W) float32 m.
    """
    edge = edges(depth_m, synthetic, edge_step)
    out = depth_m.astype(np.float64)
    noisy = synthetic & (out > 0)
    z = out[noisy]
    out[noisy] = z + rng.standard_normal(z.size) * (sigma_m + sigma_fraction * z)
    if flying_fraction > 0:
        near = ndimage.minimum_filter(np.where(depth_m > 0, depth_m, np.inf), size=3)
        far = ndimage.maximum_filter(depth_m, size=3)
        flying = edge & (rng.random(out.shape) < flying_fraction)
        w = rng.random(out.shape)
        out[flying] = near[flying] + w[flying] * (far[flying] - near[flying])
    lo, hi = range_m
    out[noisy & ((depth_m < lo) | (depth_m > hi))] = 0.0
    return np.maximum(out, 0.0).astype(np.float32)


def occluded_from(depth_m: np.ndarray, shift_px: float, synthetic: np.ndarray | None = None) -> np.ndarray:
    """(H, W) bool: pixels a second viewpoint ``baseline`` along +x cannot see (``shift_px`` = fx baseline).

    A pixel at column u and depth z lands at u - shift_px / z in the second view (rectified, same intrinsics);
    a nearer surface to its right that lands at or left of it hides it there. Rows are independent: a running
    minimum from the right. With ``synthetic`` (H, W) bool, a pixel outside it is kept only where the shadow
    is cast by synthetic pixels (a real frame's own shadows are already in its holes).
    """
    hidden = _hidden(depth_m, shift_px)
    if synthetic is None or synthetic.all():
        return hidden
    return hidden & (synthetic | ~_hidden(np.where(synthetic, 0, depth_m), shift_px))


def edges(depth_m: np.ndarray, synthetic: np.ndarray | None = None, step: float = 0.03) -> np.ndarray:
    """(H, W) bool: pixels next to a depth edge, a 4-neighbour of valid depth more than ``step`` x the nearer
    depth away (3 %, as procedural rooms' holes); with ``synthetic`` (H, W) bool, only edges with a synthetic
    pixel on at least one side."""
    d = np.asarray(depth_m, np.float32)
    s = np.ones(d.shape, bool) if synthetic is None else synthetic
    out = np.zeros(d.shape, bool)
    for axis in (0, 1):
        a, b = (d[:-1], d[1:]) if axis == 0 else (d[:, :-1], d[:, 1:])
        sa, sb = (s[:-1], s[1:]) if axis == 0 else (s[:, :-1], s[:, 1:])
        jump = (a > 0) & (b > 0) & (np.abs(a - b) > step * np.minimum(a, b)) & (sa | sb)
        if axis == 0:
            out[:-1] |= jump
            out[1:] |= jump
        else:
            out[:, :-1] |= jump
            out[:, 1:] |= jump
    return out


def _hidden(depth_m: np.ndarray, shift_px: float) -> np.ndarray:
    w = depth_m.shape[1]
    landed = np.where(depth_m > 0, np.arange(w)[None, :] - shift_px / np.where(depth_m > 0, depth_m, 1.0), np.inf)
    # Least landing column among the pixels right of each pixel.
    right = np.minimum.accumulate(landed[:, ::-1], axis=1)[:, ::-1]
    right = np.concatenate([right[:, 1:], np.full((len(right), 1), np.inf)], axis=1)
    return (depth_m > 0) & (right <= landed)


def _lateral(depth_m: np.ndarray, rng: np.random.Generator, synthetic: np.ndarray, sigma_px: float
             ) -> tuple[np.ndarray, np.ndarray]:
    """(depth (H, W) float32 m, synthetic (H, W) bool): depth sampled at a per-pixel offset N(0, sigma_px) rounded
    to whole pixels where the pixel or the one it samples is synthetic (an object's edge moves into a real frame
    too), and those pixels, whose depth is now synthetic."""
    h, w = depth_m.shape
    dv, du = np.rint(rng.standard_normal((2, h, w)) * sigma_px).astype(int)
    rows = np.clip(np.arange(h)[:, None] + dv, 0, h - 1)
    cols = np.clip(np.arange(w)[None, :] + du, 0, w - 1)
    moved = synthetic | synthetic[rows, cols]
    return np.where(moved, depth_m[rows, cols], depth_m).astype(np.float32), moved
