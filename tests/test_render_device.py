"""The Cycles device option: ``render.device`` / ``--device`` (auto | cpu | cuda | optix), recorded per shard."""

from __future__ import annotations

import json
import subprocess
import sys

import h5py
import pytest
import yaml

from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.dataset_spec.config import load_config
from xsection_toolkit.pipelines import synthetic

pytestmark = pytest.mark.blender

TINY = {"objects": {"type": "embedded", "names": ["tomato_soup_can"]}, "views_per_object": 2, "samples_per_shard": 2,
        "image": {"width": 160, "height": 120, "intrinsics": "nyu"}, "background": {"type": "none"},
        "render": {"samples": 1, "denoise": False}, "camera": {"distance_m": [0.3, 0.4]}, "min_visible_px": 16}


def test_auto_renders_on_the_cpu_and_records_it_where_cycles_sees_no_gpu(renderer, tmp_path):
    import bpy

    from xsection_toolkit.blender_addon import compat

    if compat.visible_gpus():
        pytest.skip(f"Cycles sees a GPU here: {compat.visible_gpus()}")
    # The session fixture is opened with the default device, auto.
    assert renderer.render_device["type"] == "CPU" and renderer.render_device["name"]
    assert bpy.context.scene.cycles.device == "CPU"
    report = synthetic.run(load_config(None, TINY), tmp_path / "ds", progress=False, renderer=renderer)
    manifest = report["manifest"]
    assert manifest["render_devices"] == [renderer.render_device]
    assert all(e["render_device"] == renderer.render_device for e in manifest["shards"])
    with h5py.File(spec.shard_paths(tmp_path / "ds")[0], "r") as h5:
        assert json.loads(h5.attrs["render_device"]) == renderer.render_device


def test_cuda_without_a_cuda_device_fails_naming_the_field(tmp_path):
    from xsection_toolkit.blender_addon import compat

    if any("(CUDA)" in g for g in compat.visible_gpus()):
        pytest.skip("Cycles sees a CUDA device here")
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    out = tmp_path / "ds"
    r = subprocess.run([sys.executable, "-m", "xsection_toolkit.cli", "dataset", "--config", str(cfg), "--out",
                        str(out), "--device", "cuda", "--quiet"], capture_output=True, text=True)
    assert r.returncode == 2, r.stderr
    assert "render.device" in r.stderr and "no CUDA device" in r.stderr
    assert not any(out.rglob("*.h5"))
