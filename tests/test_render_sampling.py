"""RGB sampling and denoiser settings: config keys reach the scene and the scene's settings reach Cycles."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from xsection_toolkit.dataset_spec.config import ConfigError, load_config
from xsection_toolkit.dataset_spec.scene import SAMPLING_FIELDS, SceneError, scene_from_dict
from xsection_toolkit.pipelines.synthetic import SyntheticDataset

pytestmark = pytest.mark.blender

CHOSEN = {"max_bounces": 2, "adaptive_threshold": 0.05, "light_tree": False, "denoise_quality": "balanced",
          "denoise_prefilter": "none", "denoise_guides": "albedo", "sampling_pattern": "blue_noise"}


def test_config_keys_reach_the_scene_and_cycles(renderer):
    import bpy

    config = load_config(None, {"objects": {"type": "embedded", "names": ["tomato_soup_can"]}, "views_per_object": 1,
                                "image": {"width": 160, "height": 120, "intrinsics": "nyu"},
                                "background": {"type": "none"}, "render": {"samples": 2, **CHOSEN}})
    ds = SyntheticDataset(config)
    scene = ds.scene(ds.plan(0))
    assert {k: getattr(scene.render, k) for k in SAMPLING_FIELDS} == CHOSEN
    res = renderer.render(scene, ("rgb",))
    assert res.rgb is not None and (res.alpha > 0.5).any()
    cyc = bpy.context.scene.cycles
    assert (cyc.max_bounces, cyc.use_adaptive_sampling, cyc.use_light_tree) == (2, True, False)
    assert cyc.sampling_pattern == "BLUE_NOISE"
    assert np.isclose(cyc.adaptive_threshold, 0.05)
    assert (cyc.denoising_quality, cyc.denoising_prefilter, cyc.denoising_input_passes) == \
        ("BALANCED", "NONE", "RGB_ALBEDO")
    # The data pass of the same view keeps every pixel at its one sample.
    renderer.render(dataclasses.replace(scene, render=dataclasses.replace(scene.render, passes=("depth",))))
    assert not cyc.use_adaptive_sampling
    assert cyc.sampling_pattern == "TABULATED_SOBOL"


def test_blue_noise_pattern_changes_the_rgb_render(renderer):
    """The same 4-spp view, undenoised: the classic pattern repeats itself exactly, blue noise gives other pixels."""
    config = load_config(None, {"objects": {"type": "embedded", "names": ["tomato_soup_can"]}, "views_per_object": 1,
                                "image": {"width": 32, "height": 24, "intrinsics": "nyu"},
                                "camera": {"distance_m": [0.35, 0.4], "center_jitter": 0.0},
                                "background": {"type": "none"},
                                "render": {"samples": 4, "denoise": False, "region": "full"}})
    ds = SyntheticDataset(config)
    scene = ds.scene(ds.plan(0))
    assert scene.render.sampling_pattern == "tabulated_sobol"  # the default until a measurement says otherwise

    def rgb(pattern):
        res = renderer.render(dataclasses.replace(scene, render=dataclasses.replace(
            scene.render, sampling_pattern=pattern)), ("rgb",))
        return res.rgb.astype(np.int16), res.alpha

    classic, alpha = rgb("tabulated_sobol")
    obj = alpha > 0.5
    assert obj.sum() >= 20
    assert np.array_equal(rgb("tabulated_sobol")[0], classic)
    blue = rgb("blue_noise")[0]
    assert np.abs(blue - classic)[obj].mean() > 0.5


def test_classic_pattern_keeps_old_config_hashes():
    from xsection_toolkit.dataset_spec import shards as spec
    from xsection_toolkit.pipelines.synthetic import _hashed_config

    config = load_config(None, {"render": {"sampling_pattern": "tabulated_sobol"}})
    old = {**config, "render": {k: v for k, v in config["render"].items() if k != "sampling_pattern"}}
    assert spec.config_hash(_hashed_config(config)) == spec.config_hash(_hashed_config(old))
    blue = load_config(None, {"render": {"sampling_pattern": "blue_noise"}})
    assert spec.config_hash(_hashed_config(blue)) != spec.config_hash(_hashed_config(old))


def test_bad_sampling_values_name_the_field(tmp_path):
    with pytest.raises(ConfigError, match=r"field .render\.denoise_quality."):
        load_config(None, {"render": {"denoise_quality": "ultra"}})
    with pytest.raises(ConfigError, match=r"field .render\.sampling_pattern."):
        load_config(None, {"render": {"sampling_pattern": "sobol_burley"}})
    with pytest.raises(SceneError, match="adaptive_threshold"):
        scene_from_dict({"camera": {"K": [[100, 0, 80], [0, 100, 60], [0, 0, 1]], "width": 160, "height": 120,
                                    "world_from_camera": np.eye(4).tolist()},
                         "objects": [], "render": {"adaptive_threshold": -1}})
    with pytest.raises(SceneError, match=r"render\.sampling_pattern"):
        scene_from_dict({"camera": {"K": [[100, 0, 80], [0, 100, 60], [0, 0, 1]], "width": 160, "height": 120,
                                    "world_from_camera": np.eye(4).tolist()},
                         "objects": [], "render": {"sampling_pattern": "blue"}})
