"""README's loading lines, one block per format (HDF5 shards, WebDataset tars, BOP scenes), run exactly as written
(``DIR`` replaced by a real output folder) against what the toolkit writes: analytic shards and their export (no
Blender), and tiny real runs of ``xsection dataset`` with ``output.format: webdataset`` and ``xsection scenes``.
Each block's results are compared with the toolkit's own readers."""

from __future__ import annotations

import re
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import require

from xsection_toolkit.dataset_spec import bop
from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.pipelines import export

REPO = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"<!-- loads: (\w+) -->\n```python\n(.*?)```", re.S)


def readme_blocks() -> dict[str, str]:
    """The README's marked loading blocks by format."""
    return dict(BLOCK.findall((REPO / "README.md").read_text()))


def run_block(name: str, folder: Path) -> dict:
    """Execute README block ``name`` with ``DIR`` as ``folder``; returns the names it defined."""
    code = readme_blocks()[name]
    namespace: dict = {}
    exec(compile(code.replace("DIR", str(folder)), f"README.md[{name}]", "exec"), namespace)  # noqa: S102
    return namespace


def test_the_readme_has_one_short_block_per_format():
    blocks = readme_blocks()
    assert sorted(blocks) == ["bop", "hdf5", "webdataset"]
    for name, code in blocks.items():
        lines = code.strip().splitlines()
        assert lines[0].startswith("import ") and len(lines) <= 4, (name, lines)  # the imports and three lines


def check_hdf5(folder: Path) -> None:
    ns = run_block("hdf5", folder)
    with h5py.File(spec.shard_paths(folder)[0], "r") as h5:
        rows = [spec.read_sample(h5, r) for r in range(int(h5.attrs["num_samples"]))]
    for name in ("rgb", "depth", "thickness"):
        want = np.stack([r[name] for r in rows])
        assert ns[name].dtype == want.dtype and np.array_equal(ns[name], want), name
    assert ns["rgb"].shape[1:] == (96, 128, 3)
    ns["f"].close()


def check_webdataset(folder: Path, hdf5_root: Path) -> None:
    ns = run_block("webdataset", folder)
    # The loop leaves the last sample's arrays: the last sample of the last shard.
    last = spec.shard_paths(hdf5_root)[-1]
    with h5py.File(last, "r") as h5:
        want = spec.read_sample(h5, int(h5.attrs["num_samples"]) - 1)
    assert np.array_equal(ns["depth"], want["depth"]) and ns["depth"].dtype == np.float32
    assert np.array_equal(ns["thickness"], want["thickness"])
    assert ns["meta"]["source"]["file"] == last.name


def check_bop(root: Path) -> None:
    ns = run_block("bop", root)
    im = bop.read_scene(bop.scene_dir(root, "train_pbr", 0))[0]
    visible = [m for m in im.masks(visible=True) if m.any()]
    assert len(ns["visib"]) == len(visible) >= 1
    for got, want in zip(ns["visib"], visible):
        assert got.dtype == np.uint8 and np.array_equal(got.astype(bool), want)
    assert np.array_equal(ns["depth_mm"], im.depth_mm()) and ns["depth_mm"].max() > 100
    assert np.array_equal(ns["thickness_mm"], im.extra_mm("thickness")) and ns["thickness_mm"].max() > 1


# -- no Blender: the shard writer's output and its export ---------------------------------------------------------
@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    from xsection_toolkit.trainer.toydata import write_toy_dataset

    root = write_toy_dataset(tmp_path_factory.mktemp("toy") / "ds", 2, 3, val_every=2)
    out = tmp_path_factory.mktemp("toy-wds") / "wds"
    export.export_webdataset(root, out, 4, progress=False, validate=False)  # toy shards lack the engine's attributes
    return root, out


def test_hdf5_lines_on_written_shards(toy):
    check_hdf5(toy[0])


def test_webdataset_lines_on_an_export(toy):
    require("webdataset", "pip install webdataset")
    check_webdataset(toy[1], toy[0])


# -- real runs ----------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def rendered_run(renderer, tmp_path_factory) -> Path:
    """``xsection dataset`` of 2 samples with ``output.format: webdataset``."""
    from xsection_toolkit.dataset_spec.config import load_config
    from xsection_toolkit.pipelines import synthetic

    config = load_config(None, {"objects": {"type": "embedded", "names": ["mug"]}, "views_per_object": 2,
                                "validation_fraction": 0.0, "samples_per_shard": 1, "image": {"width": 160, "height": 120},
                                "render": {"samples": 1, "denoise": False}, "background": {"type": "procedural",
                                                                                             "count": 1},
                                "output": {"format": "webdataset"}})
    out = tmp_path_factory.mktemp("readme-run") / "ds"
    synthetic.run(config, out, progress=False, renderer=renderer)
    return out


@pytest.fixture(scope="module")
def rendered_scenes(renderer, tmp_path_factory) -> Path:
    """``xsection scenes`` of 1 scene, 1 view at 80x60, 2 objects."""
    from xsection_toolkit.pipelines import scenes

    config = scenes.load_scenes_config(REPO / "configs" / "scenes.yaml", {
        "image": {"width": 80, "height": 60}, "render": {"samples": 1, "denoise": False},
        "background": {"type": "none"},
        "scenes": {"num_scenes": 1, "views_per_scene": 1, "objects_per_scene": [2, 2]}})
    out = tmp_path_factory.mktemp("readme-bop") / "bop"
    scenes.run(config, out, progress=False, renderer=renderer)
    return out


def test_hdf5_and_webdataset_lines_on_a_rendered_run(rendered_run):
    require("webdataset", "pip install webdataset")
    check_hdf5(rendered_run)
    check_webdataset(rendered_run / export.RUN_EXPORT_DIR, rendered_run)


def test_bop_lines_on_rendered_scenes(rendered_scenes):
    require("pycocotools", "pip install pycocotools")
    check_bop(rendered_scenes)
