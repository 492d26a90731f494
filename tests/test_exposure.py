"""Exposure that holds with clutter: the plan's per-sample exposure, the clipped-fraction statistic of
``xsection preview`` and the warning of ``xsection validate``, and real renders (Cycles' light units against the
exposure's formula; the default config's crops stay unclipped where the drawn watts burn them out)."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml

from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.dataset_spec.config import ConfigError, intrinsics, load_config
from xsection_toolkit.pipelines import plan, validate
from xsection_toolkit.pipelines.dataset_preview import clipped_fraction, write_preview
from xsection_toolkit.trainer.toydata import write_toy_dataset

ROOT = Path(__file__).resolve().parents[1]
W, H, PER_SHARD = 20, 15, 4  # 2 % of 300 px is a whole number of pixels


# -- the statistic and the warning (hand-made shard arrays, no Blender) -----------------------------------------

def test_clipped_fraction_counts_pixels_with_any_channel_at_255():
    rgb = np.full((3, H, W, 3), 254, np.uint8)  # 254 is not clipped
    rgb[1, :3, :, 0] = 255  # 3 rows of 12, red only
    rgb[2, 0, :4] = 255  # 4 pixels, all channels
    rgb[2, 5, 0, 2] = 255  # one more, blue only
    np.testing.assert_array_equal(clipped_fraction(rgb), [0.0, 3 / H, 5 / (W * H)])
    with pytest.raises(ValueError, match="uint8"):
        clipped_fraction(rgb.astype(np.float32))


@pytest.fixture
def toy(tmp_path) -> Path:
    root = write_toy_dataset(tmp_path / "ds", num_shards=2, per_shard=PER_SHARD, val_every=2, width=W, height=H)
    for path in spec.shard_paths(root):
        with h5py.File(path, "a") as h5:
            h5.attrs["num_items"] = PER_SHARD  # the shard engine's attribute; the toy writer has no engine behind it
    return root


def _set_rgb(root: Path, clipped_px: list[int]) -> None:
    """Give crop k of the dataset (shard-major) exactly ``clipped_px[k]`` pixels at 255 (green only), the rest
    at most 200."""
    k = 0
    for path in spec.shard_paths(root):
        with h5py.File(path, "a") as h5:
            rgb = np.minimum(h5["rgb"][()], 200)
            for r in range(len(rgb)):
                rgb[r].reshape(-1, 3)[: clipped_px[k], 1] = 255
                k += 1
            h5["rgb"][...] = rgb


def _exposure_warnings(root: Path) -> list[str]:
    report = validate.validate_dataset(root, checksums=False)  # content digests are not what is under test
    assert report.ok, report.problems
    return [w for w in report.warnings if "'rgb'" in w]


def test_validate_warns_on_a_burnt_out_median_and_on_many_burnt_crops(toy):
    n, px = 2 * PER_SHARD, W * H
    _set_rgb(toy, [0] * n)
    assert _exposure_warnings(toy) == []
    # The median at the threshold is no warning, just above it is.
    at = int(validate.MAX_CLIPPED_MEDIAN * px)
    _set_rgb(toy, [at] * n)
    assert _exposure_warnings(toy) == []
    _set_rgb(toy, [at + 1] * n)
    (line,) = _exposure_warnings(toy)
    assert f"median {(at + 1) / px:.1%}" in line and "lights.exposure" in line
    # One crop in eight burnt (over 20 %) is more than 5 % of the crops; the median stays 0.
    burnt = int(0.5 * px)
    _set_rgb(toy, [0, 0, 0, 0, 0, burnt, 0, 0])
    (line,) = _exposure_warnings(toy)
    assert "1 of 8 crops" in line and f"{spec.shard_name(1)} row 1 (50%)" in line


def test_preview_reports_the_clipped_fraction_per_dataset(toy, tmp_path):
    px = W * H
    counts = [0, 1, 2, 3, 10, 20, 40, 96]
    _set_rgb(toy, counts)
    write_preview(toy, count=2, out_dir=tmp_path / "p")
    got = json.loads((tmp_path / "p" / "stats.json").read_text())["rgb_clipped_fraction"]
    f = np.array(counts) / px
    assert got == pytest.approx({"median": np.median(f), "mean": f.mean(), "p90": np.percentile(f, 90),
                                 "max": f.max(), "crops": 8})


# -- the plan's exposure (no Blender) --------------------------------------------------------------------------

def _plans(overrides: dict, n: int = 40) -> list[plan.SamplePlan]:
    config = load_config(ROOT / "configs/default.yaml", overrides)
    return [plan.plan_sample(config, i, 11, 32, intrinsics(config)) for i in range(n)]


def test_exposure_scales_every_emitter_by_one_factor_to_the_drawn_key():
    auto, fixed = _plans({}), _plans({"lights": {"exposure": "none"}})
    lo, hi = load_config(None)["lights"]["key"]
    keys = []
    for a, b in zip(auto, fixed):
        # Everything else drawn is the same as without the exposure.
        np.testing.assert_array_equal(a.world_from_camera, b.world_from_camera)
        np.testing.assert_array_equal(a.world_from_object, b.world_from_object)
        assert (a.material, a.background_id, a.render_seed, a.seed) == (b.material, b.background_id, b.render_seed, b.seed)
        assert [(x["type"], x["position"], x["color"]) for x in a.lights] == \
            [(x["type"], x["position"], x["color"]) for x in b.lights]
        factors = [x["intensity"] / y["intensity"] for x, y in zip(a.lights, b.lights)]
        factors.append(a.world_strength / b.world_strength)
        np.testing.assert_allclose(factors, factors[0], rtol=1e-12)
        key = float(plan.white_radiance(a.lights, a.world_strength).max())
        assert lo <= key <= hi
        keys.append(key)
    # Domain randomisation stays: the exposure varies over the key range, and the drawn watts burn it out.
    assert max(keys) - min(keys) > 0.6 * (hi - lo)
    assert np.median([plan.white_radiance(b.lights, b.world_strength).max() for b in fixed]) > 1.0


def test_white_radiance_follows_the_inverse_square_law_and_light_types():
    point = {"type": "point", "position": [0.0, 0.0, 2.0], "color": [1.0, 0.5, 0.0], "intensity": 16 * np.pi ** 2}
    np.testing.assert_allclose(plan.white_radiance([point], 0.0), [1.0, 0.5, 0.0])
    np.testing.assert_allclose(plan.white_radiance([point], 0.0, point=(0.0, 0.0, 1.0)), [4.0, 2.0, 0.0])
    area = {**point, "type": "area"}
    np.testing.assert_allclose(plan.white_radiance([area], 0.25), [4.25, 2.25, 0.25])
    sun = {**point, "type": "sun", "intensity": np.pi}
    np.testing.assert_allclose(plan.white_radiance([sun, point], 0.0), [2.0, 1.0, 0.0])


def test_exposure_config_keys_are_checked(tmp_path):
    for bad, message in (({"lights": {"exposure": "bright"}}, "lights.exposure"),
                         ({"lights": {"key": [0.9, 0.2]}}, "field 'lights.key': low 0.9 exceeds high 0.2"),
                         ({"lights": {"key": [0.0, 0.5]}}, "lights.key")):
        path = tmp_path / "bad.yaml"
        path.write_text(yaml.safe_dump(bad))
        with pytest.raises(ConfigError, match=message):
            load_config(path)


# -- real renders ---------------------------------------------------------------------------------------------

def _linear(srgb8: np.ndarray) -> np.ndarray:
    s = srgb8.astype(np.float64) / 255.0
    return np.where(s <= 0.04045, s / 12.92, ((s + 0.055) / 1.055) ** 2.4)


def test_cycles_light_units_are_those_of_the_exposure(renderer):
    """A flat diffuse plate under each light type gives the radiance white_radiance predicts; its albedo is
    measured under the uniform world alone (radiance = albedo x strength, whatever the lights' units)."""
    from xsection_toolkit.dataset_spec.camera import PinholeCamera, look_at
    from xsection_toolkit.dataset_spec.scene import LightSpec, ObjectSpec, RenderSettings, Scene
    from xsection_toolkit.pipelines.clutter import plane_mesh_path
    from xsection_toolkit.pipelines.objects import default_cache_dir

    cam = PinholeCamera(np.array([[200.0, 0, 16], [0, 200.0, 12], [0, 0, 1]]), 32, 24)
    plate = [ObjectSpec(plane_mesh_path(default_cache_dir()), np.eye(4), "plate", None,
                        {"color": (1.0, 1.0, 1.0), "roughness": 1.0})]
    pose = look_at(np.array([0.3, 0.0, 1.0]), np.zeros(3))

    def radiance(lights, world):
        rs = RenderSettings(samples=32, seed=0, denoise=False, passes=("rgb",), world_color=(1.0, 1.0, 1.0),
                            world_strength=world)
        rgb = renderer.render(Scene(cam, pose, plate, lights, rs)).rgb
        return float(_linear(rgb[8:16, 12:20]).mean())

    albedo = radiance([], 0.5) / 0.5
    for kind in ("point", "spot", "area"):
        d = 1.5
        li = {"type": kind, "position": [0.0, 0.0, d], "color": [1.0, 1.0, 1.0], "intensity": 1.0}
        li["intensity"] = 0.4 / plan.white_radiance([li], 0.0)[0]  # a white plate would be at 0.4
        spec_ = LightSpec(np.array(li["position"]), kind, (1.0, 1.0, 1.0), li["intensity"], 0.01, np.zeros(3))
        assert radiance([spec_], 0.0) == pytest.approx(0.4 * albedo, rel=0.05), kind


def _clipped(config: dict, renderer, indices) -> np.ndarray:
    from xsection_toolkit.pipelines.sample import render_sample
    from xsection_toolkit.pipelines.synthetic import SyntheticDataset

    ds = SyntheticDataset(config)
    return clipped_fraction(np.stack([render_sample(ds, renderer, i, defaultdict(float))["rgb"] for i in indices]))


def test_default_config_crops_are_not_burnt_out(renderer):
    indices = [0, 23, 46, 69, 92, 105]  # six objects, one view each
    path = ROOT / "configs/default.yaml"
    now = _clipped(load_config(path), renderer, indices)
    assert np.median(now) <= validate.MAX_CLIPPED_MEDIAN, now
    drawn_watts = _clipped(load_config(path, {"lights": {"exposure": "none"}}), renderer, indices)
    assert np.median(drawn_watts) > validate.MAX_CLIPPED_MEDIAN, drawn_watts  # what the statistic is for


def test_exposure_none_hashes_as_configs_made_before_the_keys():
    """``exposure: none`` renders the drawn watts as before, so an output folder made then is resumed, not redone."""
    from xsection_toolkit.pipelines.synthetic import _hashed_config

    none = load_config(ROOT / "configs" / "default.yaml", {"lights": {"exposure": "none"}})
    before = json.loads(json.dumps(none))
    del before["lights"]["exposure"], before["lights"]["key"]
    assert spec.config_hash(_hashed_config(none)) == spec.config_hash(_hashed_config(before))
    auto = load_config(ROOT / "configs" / "default.yaml")
    assert spec.config_hash(_hashed_config(auto)) != spec.config_hash(_hashed_config(none))
