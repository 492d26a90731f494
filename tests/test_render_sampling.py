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
          "denoise_prefilter": "none", "denoise_guides": "albedo"}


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
    assert np.isclose(cyc.adaptive_threshold, 0.05)
    assert (cyc.denoising_quality, cyc.denoising_prefilter, cyc.denoising_input_passes) == \
        ("BALANCED", "NONE", "RGB_ALBEDO")
    # The data pass of the same view keeps every pixel at its one sample.
    renderer.render(dataclasses.replace(scene, render=dataclasses.replace(scene.render, passes=("depth",))))
    assert not cyc.use_adaptive_sampling


def test_bad_sampling_values_name_the_field(tmp_path):
    with pytest.raises(ConfigError, match=r"field .render\.denoise_quality."):
        load_config(None, {"render": {"denoise_quality": "ultra"}})
    with pytest.raises(SceneError, match="adaptive_threshold"):
        scene_from_dict({"camera": {"K": [[100, 0, 80], [0, 100, 60], [0, 0, 1]], "width": 160, "height": 120,
                                    "world_from_camera": np.eye(4).tolist()},
                         "objects": [], "render": {"adaptive_threshold": -1}})
