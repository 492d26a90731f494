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


# -- crops that respect the silhouette -----------------------------------------------------------------------


def test_synthetic_crops_keep_thickness_and_depth_on_their_side_of_the_silhouette(tiny):
    root, config = tiny
    for path in spec.shard_paths(root):
        f = read_fields(path)
        for i in range(len(f["mask"])):
            m = f["mask"][i] == 1
            assert np.count_nonzero(f["thickness"][i][~m]) == 0, f"{path.name} sample {i}: thickness off the mask"
            depth = f["depth"][i]
            obj_far = depth[m].max()
            bg = depth[~m]
            # The composite puts the background at least min_gap_m behind the object; a blended edge pixel
            # would sit between the two.
            halo = (bg > 0) & (bg < obj_far + config["compose"]["min_gap_m"] - 1e-4)
            assert not halo.any(), f"{path.name} sample {i}: {halo.sum()} background pixels at mixed depths"


# -- validate per sample ---------------------------------------------------------------------------------


def rewrite_shard(root: Path, shard: int, change) -> Path:
    """Write a shard again through ``write_shard`` with ``change(samples)`` applied and the manifest updated:
    a pipeline bug that writes bad data with valid checksums, which only the per-sample checks can catch."""
    path = spec.shard_paths(root)[shard]
    with h5py.File(path, "r") as h5:
        samples = [spec.read_sample(h5, r) for r in range(int(h5.attrs["num_samples"]))]
        attrs = {k: v for k, v in h5.attrs.items() if k not in ("content_sha256", "field_sha256")}
        cw, ch = int(h5.attrs["crop_width"]), int(h5.attrs["crop_height"])
    change(samples)
    digest = spec.write_shard(path, samples, attrs, cw, ch)
    manifest = json.loads((root / spec.MANIFEST).read_text())
    manifest["shards"][shard]["sha256"] = digest
    (root / spec.MANIFEST).write_text(json.dumps(manifest))
    return path


@pytest.fixture
def copy_of_tiny(tiny, tmp_path):
    root, _ = tiny
    shutil.copytree(root, tmp_path / "copy")
    return tmp_path / "copy"


def test_validate_reports_thickness_outside_the_mask(copy_of_tiny):
    def ring(samples):
        m = samples[0]["mask"]
        ys, xs = np.nonzero(m == 0)
        samples[0]["thickness"][ys[:3], xs[:3]] = 0.02

    path = rewrite_shard(copy_of_tiny, 1, ring)
    report = validate_dataset(copy_of_tiny)
    assert report.problems == [f"{path}: 'thickness' non-zero outside the mask in samples [0] (3 px)"]


def test_validate_reports_a_mask_without_thickness(copy_of_tiny):
    gaps = []

    def open_mesh(samples):  # what an open mesh leaves: the far side of the ray finds no exit
        m = samples[0]["mask"] == 1
        ys, xs = np.nonzero(m)
        samples[0]["thickness"][ys[: len(ys) // 2], xs[: len(ys) // 2]] = 0.0
        gaps.append(((samples[0]["thickness"] == 0) & m).sum() / m.sum())

    path = rewrite_shard(copy_of_tiny, 0, open_mesh)
    report = validate_dataset(copy_of_tiny)
    assert report.problems == [f"{path}: 'thickness' 0 on more than 10% of the mask in samples [0] "
                               f"(worst {gaps[0]:.0%})"]


def test_validate_reports_an_object_without_depth(copy_of_tiny):
    def no_depth(samples):
        samples[0]["depth"][samples[0]["mask"] == 1] = 0.0

    path = rewrite_shard(copy_of_tiny, 0, no_depth)
    report = validate_dataset(copy_of_tiny)
    assert report.problems == [f"{path}: 'depth' 0 on more than 50% of the mask in samples [0] (worst 100%)"]
