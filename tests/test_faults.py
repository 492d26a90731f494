"""Fault injection: every way found to get bad data into a dataset ends in a clear error, a repair with a
warning, or a healed shard; never in exit code 0 with bad data. Real Blender renders, real HDF5 shards."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml

from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.dataset_spec.config import load_config
from xsection_toolkit.pipelines import synthetic
from xsection_toolkit.pipelines.validate import validate_dataset

pytestmark = pytest.mark.blender

#: Two shards of one sample each: the smallest dataset that has a shard to damage and one to keep.
TINY = {
    "objects": {"type": "embedded", "names": ["tomato_soup_can"]},
    "views_per_object": 2,
    "samples_per_shard": 1,
    "image": {"width": 320, "height": 240, "intrinsics": "nyu"},
    "background": {"type": "procedural", "count": 2},
    "render": {"samples": 2, "denoise": False},
    "camera": {"distance_m": [0.3, 0.5]},
    "validation_fraction": 0.0,
}


def write_config(folder: Path, **changes) -> Path:
    cfg = json.loads(json.dumps(TINY))
    cfg.update(changes)
    path = folder / "config.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def xsection(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "xsection_toolkit.cli", *args], capture_output=True, text=True)


def read_fields(path: Path) -> dict:
    with h5py.File(path, "r") as h5:
        return {f.name: h5[f.name][()] for f in spec.FIELDS}


def flip_pixel(path: Path, field: str = "thickness", where=(0, 40, 60)) -> None:
    """Change one value of a shard in place, attributes untouched (what bit rot or a stray write does)."""
    with h5py.File(path, "r+") as h5:
        data = h5[field][()]
        data[where] = data[where] + 0.25 if data.dtype.kind == "f" else data[where] ^ 1
        h5[field][...] = data


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, renderer):
    root = tmp_path_factory.mktemp("tiny")
    config = load_config(write_config(root))
    synthetic.run(config, root / "data", progress=False, renderer=renderer)
    return root / "data", config


# -- shard integrity ---------------------------------------------------------------------------------------


def test_rerun_heals_a_shard_changed_in_place(tiny, tmp_path, renderer):
    root, config = tiny
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    shard = copy / "shards" / "shard-00001.h5"
    before = read_fields(shard)
    kept_mtime = (copy / "shards" / "shard-00000.h5").stat().st_mtime_ns
    flip_pixel(shard)
    report = synthetic.run(config, copy, progress=False, renderer=renderer)
    assert report["samples_rendered"] == 1  # the damaged shard, and only it, was rendered again
    assert (copy / "shards" / "shard-00000.h5").stat().st_mtime_ns == kept_mtime
    after = read_fields(shard)
    for name, value in before.items():
        np.testing.assert_array_equal(np.nan_to_num(after[name]) if value.dtype.kind == "f" else after[name],
                                      np.nan_to_num(value) if value.dtype.kind == "f" else value, err_msg=name)
    manifest = spec.read_manifest(copy)
    assert manifest["shards"][1]["sha256"] == spec.sha256_file(shard)
    assert validate_dataset(copy).ok


def test_validate_names_the_changed_shard_and_field(tiny, tmp_path):
    root, _ = tiny
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    shard = copy / "shards" / "shard-00000.h5"
    flip_pixel(shard, "depth")
    # Even a manifest that adopted the changed file's checksum does not launder it.
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["shards"][0]["sha256"] = spec.sha256_file(shard)
    (copy / "manifest.json").write_text(json.dumps(manifest))
    report = validate_dataset(copy)
    assert report.problems == [f"{shard}: 'depth': data differ from the content checksum written with the shard "
                               f"(changed or corrupt)"]
    r = xsection("validate", str(copy))
    assert r.returncode == 1 and "'depth': data differ" in r.stdout


def test_manifest_refuses_a_shard_whose_data_changed(tiny, tmp_path):
    root, config = tiny
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    flip_pixel(copy / "shards" / "shard-00000.h5", "rgb", (0, 10, 10, 1))
    with pytest.raises(spec.SpecError, match=r"shard-00000.h5: data differ .*\['rgb'\]"):
        spec.manifest_entry(copy / "shards" / "shard-00000.h5")
