"""Depth-sensor models (pipelines/sensors.py) against their formulas, on synthetic depth maps (no Blender)."""

from __future__ import annotations

import numpy as np
import pytest

from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.dataset_spec.camera import NYU_K
from xsection_toolkit.dataset_spec.config import ConfigError, load_config
from xsection_toolkit.pipelines import sensors, synthetic

K = np.array(NYU_K)
FX = K[0, 0]
H, W = 240, 320
MODELS = ("gaussian", "kinect_v1", "d435", "azure_kinect")

#: Axial std each model's published formula gives at depth z (m), with its default parameters.
AXIAL = {
    "gaussian": lambda z: 0.002 * z ** 2,
    "kinect_v1": lambda z: 0.0012 + 0.0019 * (z - 0.4) ** 2,
    "d435": lambda z: z ** 2 * 0.08 / (FX * 0.05),
    "azure_kinect": lambda z: 0.001 + 0.001 * z,
}


def wall(z: float) -> np.ndarray:
    return np.full((H, W), z, np.float32)


def box_on_wall(near: float = 1.0, far: float = 2.0, box=(140, 80, 200, 160)) -> tuple[np.ndarray, tuple]:
    """(H, W) float32 m: a box face at ``near`` over a wall at ``far``; box (x0, y0, x1, y1) px."""
    d = wall(far)
    x0, y0, x1, y1 = box
    d[y0:y1, x0:x1] = near
    return d, box


def run(model: str, depth: np.ndarray, seed: int = 0, **kw) -> np.ndarray:
    return sensors.apply(depth, np.random.default_rng(seed), K, {"model": model, **kw})


def test_none_leaves_depth_untouched():
    d, _ = box_on_wall()
    d[5:9, 5:9] = 0
    out = run("none", d)
    np.testing.assert_array_equal(out, d)
    assert out is not d and out.dtype == np.float32


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("z", [1.0, 2.0])
def test_axial_std_over_a_flat_wall_is_the_published_formula(model, z):
    out = run(model, wall(z))
    valid = out[out > 0]
    assert valid.size > 0.9 * H * W
    measured, formula = float(valid.std()), AXIAL[model](z)
    assert abs(measured / formula - 1) < 0.10, (model, z, measured, formula)
    assert abs(float(valid.mean()) - z) < 0.2 * formula  # unbiased: noise, not an offset


def test_kinect_depth_takes_quantised_disparity_levels_with_the_predicted_spacing():
    # A plane receding from 1.0 to 1.1 m down the image: every output lies on z = f b / (k / 8).
    ramp = np.repeat(np.linspace(1.0, 1.1, H, dtype=np.float32)[:, None], W, axis=1)
    out = run("kinect_v1", ramp, lateral_px=0.0, edge_dropout=0.0)
    fb = 580.0 * 0.075
    k = 8 * fb / out[out > 0].astype(np.float64)
    assert np.abs(k - np.round(k)).max() < 1e-3
    levels = np.unique(out[out > 0].astype(np.float64))
    assert 30 < levels.size < 60  # about 0.1 m / 2.9 mm levels, noise spreads them a few more
    near_1m = levels[(levels > 1.0) & (levels < 1.03)]
    spacing = np.diff(near_1m)
    predicted = near_1m[:-1] ** 2 * 0.125 / fb  # z^2 subpixel / (f b): 2.87 mm at 1 m
    np.testing.assert_allclose(spacing, predicted, rtol=0.02)


def test_kinect_projector_shadow_is_a_band_left_of_the_object_and_none_right():
    d, (x0, y0, x1, y1) = box_on_wall(1.0, 2.0)
    out = run("kinect_v1", d, lateral_px=0.0, edge_dropout=0.0)
    band = FX * 0.075 * (1 / 1.0 - 1 / 2.0)  # 19.5 px
    rows = slice(y0, y1)
    assert (out[rows, x0 - int(band):x0] == 0).all()  # the band away from the projector (+x) is dark
    assert (out[rows, x0 - int(band) - 2:x0 - int(band) - 1] > 0).all()  # and no wider
    assert (out[rows, x1:] > 0).all()  # the projector's side keeps its depth
    assert (out[rows, x0:x1] > 0).all()
    # With lateral noise and edge dropout the band stays on the left and the right edge loses only a few pixels.
    ragged = run("kinect_v1", d)
    assert (ragged[rows, x0 - int(band) + 3:x0 - 3] == 0).all()
    assert (ragged[rows, x1 + 3:] > 0).all()


def test_d435_invalid_band_on_the_left_edge_and_occlusion_left_of_objects():
    out = run("d435", wall(1.0))
    band = FX * 0.05 / 1.0  # 25.9 px: the right imager's view begins there
    assert (out[:, :int(band) - 1] == 0).all() and (out[:, int(band) + 1:] > 0).all()
    window = sensors.apply(wall(1.0), np.random.default_rng(0), K, {"model": "d435"}, x_offset=100)
    assert (window > 0).all()  # a window right of the band has none
    d, (x0, y0, x1, y1) = box_on_wall(1.0, 2.0)
    out = run("d435", d)
    occ = FX * 0.05 * (1 / 1.0 - 1 / 2.0)  # 13 px
    assert (out[y0:y1, x0 - int(occ):x0] == 0).all() and (out[y0:y1, x0 - int(occ) - 2] > 0).all()
    assert (out[y0:y1, x1:] > 0).all()
    assert (run("d435", wall(0.15)) == 0).all()  # disparity 173 px is past the 126 px search range


def test_azure_kinect_flying_pixels_only_at_discontinuities_and_between_the_depths():
    d, box = box_on_wall(1.0, 2.0)
    out = run("azure_kinect", d)
    edge = sensors.edges(d)
    off = np.abs(out - d) > 5 * (0.001 + 0.001 * d)  # beyond its noise
    assert off.any() and not (off & ~edge).any()
    v = out[off]
    assert (v > 1.0 - 0.01).all() and (v < 2.0 + 0.02).all()
    assert ((v > 1.05) & (v < 1.95)).mean() > 0.8  # mixed, not snapped to either side
    assert 0.3 < off.sum() / edge.sum() < 0.6  # flying_fraction 0.5 of the edge pixels
    assert (run("azure_kinect", wall(3.5)) == 0).all()  # beyond the WFOV binned range


@pytest.mark.parametrize("model", MODELS)
def test_each_model_is_deterministic_per_seed(model):
    d, _ = box_on_wall(0.8, 1.8)
    a, b, c = run(model, d, seed=3), run(model, d, seed=3), run(model, d, seed=4)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert not np.array_equal(a, d)


@pytest.mark.parametrize("model", MODELS)
def test_a_real_background_keeps_its_depth_except_where_the_object_acts(model):
    d, (x0, y0, x1, y1) = box_on_wall(1.0, 2.0)
    d[:, 260:] = 1.5  # the real frame's own step: its shadow and edges are the real sensor's business
    obj = np.zeros(d.shape, bool)
    obj[y0:y1, x0:x1] = True
    out = sensors.apply(d, np.random.default_rng(0), K, {"model": model}, synthetic=obj)
    near = np.zeros(d.shape, bool)
    near[y0 - 3:y1 + 3, x0 - 25:x1 + 3] = True  # the box, its edges and the shadow it casts
    np.testing.assert_array_equal(out[~near], d[~near])
    assert not np.array_equal(out[obj], d[obj])
    if model == "kinect_v1":
        assert (out[y0 + 3:y1 - 3, x0 - 15:x0 - 3] == 0).all()  # the object's shadow falls on the real frame


def test_params_fill_defaults_and_reject_what_a_model_does_not_take():
    assert sensors.params(None) == {"model": "none"}
    assert sensors.params({"model": "d435", "baseline_m": 0.055})["baseline_m"] == 0.055
    assert sensors.params({"model": "d435"})["subpixel_px"] == 0.08
    with pytest.raises(ValueError, match="lateral_px"):
        sensors.params({"model": "d435", "lateral_px": 1.0})
    with pytest.raises(ValueError, match="kinect_v2"):
        sensors.params({"model": "kinect_v2"})
    with pytest.raises(ConfigError, match="sensor"):
        load_config(None, {"sensor": {"model": "d435", "lateral_px": 1.0}})
    with pytest.raises(ConfigError, match="sensor.model"):
        load_config(None, {"sensor": {"model": "kinect_v2"}})
    assert load_config(None, {"sensor": {"model": "kinect_v1", "range_m": [0.5, 4.0]}})["sensor"]["range_m"] == [0.5, 4.0]


def test_sensor_none_hashes_like_a_config_without_the_section():
    def digest(config):
        return spec.config_hash(synthetic._hashed_config(config))

    plain = load_config(None, {})
    assert "sensor" not in plain
    assert digest(load_config(None, {"sensor": {"model": "none"}})) == digest(plain)
    kinect = digest(load_config(None, {"sensor": {"model": "kinect_v1"}}))
    assert kinect != digest(plain)
    assert kinect == digest(load_config(None, {"sensor": {"model": "kinect_v1", "baseline_m": 0.075}}))
    assert kinect != digest(load_config(None, {"sensor": {"model": "kinect_v1", "baseline_m": 0.08}}))


def test_a_rendered_sample_with_a_sensor_model_differs_and_repeats(renderer):
    small = {"objects": {"type": "embedded", "names": ["tomato_soup_can"]}, "views_per_object": 1,
             "image": {"width": 320, "height": 240, "intrinsics": "nyu"}, "camera": {"distance_m": [0.5, 0.6]},
             "background": {"type": "procedural", "count": 2}, "render": {"samples": 2, "denoise": False}}
    plain = synthetic.render_sample(synthetic.SyntheticDataset(load_config(None, small)), renderer, 0)
    ds = synthetic.SyntheticDataset(load_config(None, {**small, "sensor": {"model": "kinect_v1"}}))
    a, b = synthetic.render_sample(ds, renderer, 0), synthetic.render_sample(ds, renderer, 0)
    np.testing.assert_array_equal(a["depth"], b["depth"])
    np.testing.assert_array_equal(a["mask"], plain["mask"])
    both = (a["depth"] > 0) & (plain["depth"] > 0)
    assert not np.array_equal(a["depth"], plain["depth"]) and both.mean() > 0.3
    assert np.median(np.abs(a["depth"][both] - plain["depth"][both])) < 0.02  # noise of millimetres, not a new view
