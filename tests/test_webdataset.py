"""``xsection export --to webdataset`` and the trainer reading the tars it writes.

Datasets are small real shard folders (analytic ellipsoid crops written with ``write_shard``, with the shard
engine's ``num_items`` attribute and a manifest re-sealed as the engine writes it), so no Blender is needed. The
tars are read back with the ``webdataset`` package alone, as a user would.
"""

from __future__ import annotations

import json
import shutil
import tarfile
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import require

from xsection_toolkit.cli import main
from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.dataset_spec import webdataset as layout
from xsection_toolkit.pipelines import export
from xsection_toolkit.trainer.toydata import write_toy_dataset

wds = require("webdataset", "pip install webdataset")


def engine_like(root: Path) -> Path:
    """A toy folder as the shard engine leaves it: ``num_items`` on each shard, sha256 and counts in the manifest."""
    for path in spec.shard_paths(root):
        with h5py.File(path, "a") as h5:
            h5.attrs["num_items"] = int(h5.attrs["num_samples"])
    manifest = spec.read_manifest(root)
    for e in manifest["shards"]:
        e["sha256"] = spec.sha256_file(root / spec.SHARD_DIR / e["file"])
    manifest["num_samples"] = sum(e["num_samples"] for e in manifest["shards"])
    spec.write_json_atomic(root / spec.MANIFEST, manifest)
    return root


@pytest.fixture(scope="module")
def seven(tmp_path_factory) -> Path:
    """7 samples in one shard, every third in val, 32x24 crops."""
    return engine_like(write_toy_dataset(tmp_path_factory.mktemp("seven") / "ds", 1, 7, val_every=3, width=32,
                                         height=24))


@pytest.fixture(scope="module")
def seven_wds(seven, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("seven-wds") / "wds"
    assert main(["export", str(seven), "--to", "webdataset", "--out", str(out), "--samples-per-tar", "3",
                 "--no-progress"]) == 0
    return out


def tars(out: Path) -> list[str]:
    return [str(p) for p in sorted(out.glob("shard-*.tar"))]


def test_webdataset_package_yields_every_array_of_the_hdf5_shard_exactly(seven, seven_wds):
    samples = list(wds.WebDataset(tars(seven_wds), shardshuffle=False).decode())
    assert len(samples) == 7
    with h5py.File(spec.shard_paths(seven)[0], "r") as h5:
        for s in samples:
            meta = s["json"]
            assert (meta["source"]["file"], meta["key"]) == (spec.shard_name(0), s["__key__"])
            want = spec.read_sample(h5, meta["source"]["row"])
            for f in layout.array_fields(want):
                got = s[layout.member_suffix(f.name)]
                assert isinstance(got, np.ndarray) and got.dtype == np.dtype(f.dtype), f.name
                assert got.shape == want[f.name].shape, f.name
                assert np.array_equal(got, want[f.name], equal_nan=True), f.name
            assert meta["params"] == want["params"]
            assert meta["split"] == spec.SPLITS[int(want["split"])]
            assert meta["object_name"] == "ellipsoid"
            assert meta["align_median_m"] is None  # NaN in the shard; strict JSON has no NaN
            assert meta["units"]["depth"] == "m" and meta["units"]["object_id"] == "1"
    assert [s["json"]["source"]["row"] for s in samples] == list(range(7))  # manifest order


def test_at_most_samples_per_tar_and_key_to_shard(seven_wds):
    counts = {}
    for path in tars(seven_wds):
        with tarfile.open(path) as tar:
            counts[Path(path).name] = sorted({m.name.partition(".")[0] for m in tar})
    assert [len(v) for v in counts.values()] == [3, 3, 1]
    want = {key: name for name, keys in counts.items() for key in keys}
    assert json.loads((seven_wds / layout.KEY_TO_SHARD).read_text()) == want
    assert len(want) == 7  # keys are unique
    info = json.loads((seven_wds / layout.INFO).read_text())
    assert [t["file"] for t in info["tars"]] == list(counts)
    assert [t["num_samples"] for t in info["tars"]] == [3, 3, 1]
    assert info["num_samples"] == 7 and info["splits"] == {"train": 5, "val": 2, "test_objects": 0}
    assert (info["crop_width"], info["crop_height"]) == (32, 24)
    assert info["fields"]["K"]["member"] == "k.npy" and info["units"]["thickness"] == "m"
    assert info["config_hash"] == spec.config_hash({"toy": 0})
    for t in info["tars"]:
        assert spec.sha256_file(seven_wds / t["file"]) == t["sha256"]
    assert not list(seven_wds.glob("*.tmp-*"))


@pytest.mark.parametrize("n", ["1001", "0"])
def test_samples_per_tar_out_of_range_is_refused(seven, tmp_path, capsys, n):
    assert main(["export", str(seven), "--to", "webdataset", "--out", str(tmp_path / "w"), "--samples-per-tar", n,
                 "--no-progress"]) == 2
    assert f"--samples-per-tar {n}: must be 1 to 1000" in capsys.readouterr().err
    assert not (tmp_path / "w").exists()


def test_a_corrupted_shard_is_refused_by_name(seven, tmp_path, capsys):
    root = tmp_path / "ds"
    shutil.copytree(seven, root)
    bad = spec.shard_paths(root)[0]
    with h5py.File(bad, "a") as h5:
        h5["thickness"][1] = h5["thickness"][1] + np.float32(0.01)
    out = tmp_path / "w"
    assert main(["export", str(root), "--to", "webdataset", "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"{bad}: sha256 differs from the manifest" in err
    assert f"{bad}: 'thickness': data differ from the content checksum" in err
    assert not out.exists()


def test_a_failed_tar_leaves_no_file_and_no_info(seven, tmp_path, monkeypatch):
    calls = []

    def fail_in_second_tar(tar, key, members):
        calls.append(key)
        if len(calls) == 5:
            raise OSError("disk full")
        add_sample(tar, key, members)

    add_sample = layout.add_sample
    monkeypatch.setattr(layout, "add_sample", fail_in_second_tar)
    out = tmp_path / "w"
    with pytest.raises(OSError, match="shard-000001.tar: could not write"):
        export.export_webdataset(seven, out, 3, progress=False)
    assert sorted(p.name for p in out.iterdir()) == ["shard-000000.tar"]  # complete, or absent


def test_reexport_replaces_an_earlier_export_and_refuses_a_foreign_folder(seven, tmp_path):
    out = tmp_path / "w"
    export.export_webdataset(seven, out, 2, progress=False)
    assert len(tars(out)) == 4
    info = export.export_webdataset(seven, out, 1000, progress=False, validate=False)
    assert tars(out) == [str(out / "shard-000000.tar")] and info["tars"][0]["num_samples"] == 7
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not empty and not an export"):
        export.export_webdataset(seven, tmp_path / "other", progress=False)
    with pytest.raises(ValueError, match="is an HDF5 dataset folder"):
        export.export_webdataset(seven, seven, progress=False)


# -- the trainer reads the export as it reads the HDF5 folder --------------------------------------------------
@pytest.fixture(scope="module")
def crops(tmp_path_factory):
    """10 samples of the default crop size in 2 shards of 5, every fourth in val; exported 4 per tar, so a tar
    holds samples of both shards."""
    root = engine_like(write_toy_dataset(tmp_path_factory.mktemp("crops") / "ds", 2, 5, val_every=4, seed=2))
    out = tmp_path_factory.mktemp("crops-wds") / "wds"
    export.export_webdataset(root, out, 4, progress=False)
    return root, out


@pytest.mark.torch
@pytest.mark.parametrize("inputs", ["ds", "rgbd+scale"])
@pytest.mark.parametrize("split", ["train", "val", None])
def test_trainer_gives_identical_batches_from_hdf5_and_webdataset(crops, split, inputs):
    torch = require("torch", "pip install -e '.[train]'")
    import pickle

    from xsection_toolkit.trainer.data import ShardDataset

    a, b = (ShardDataset(r, split, inputs) for r in crops)
    assert len(a) == len(b) == {"train": 8, "val": 2, None: 10}[split]
    assert (a.crop_size, a.crop_margin) == (b.crop_size, b.crop_margin)
    order = np.random.default_rng(0).permutation(len(a)).tolist()
    for batch in (order, sorted(order), order[:1]):
        for x, y in zip(a.get_batch(batch), b.get_batch(batch)):
            assert x.dtype == y.dtype and torch.equal(x, y)
    raw_a, raw_b = a.read_raw(order, ("rgb", "K", "seed")), b.read_raw(order, ("rgb", "K", "seed"))
    assert all(np.array_equal(raw_a[k], raw_b[k]) and raw_a[k].dtype == raw_b[k].dtype for k in raw_a)
    assert a.mean_object_thickness() == b.mean_object_thickness()
    b2 = pickle.loads(pickle.dumps(b))  # as DataLoader workers receive it: the index travels, no open file
    assert torch.equal(b2.get_batch(order)[0], a.get_batch(order)[0])
    b.close(), b2.close()


@pytest.mark.torch
def test_trainer_concatenates_hdf5_and_webdataset_folders(crops):
    require("torch", "pip install -e '.[train]'")
    from xsection_toolkit.trainer.data import ShardDataset

    both = ShardDataset(list(crops), "train")
    assert len(both) == 16
    first, second = both.get_batch(list(range(8))), both.get_batch(list(range(8, 16)))
    assert all(np.array_equal(x.numpy(), y.numpy()) for x, y in zip(first, second))


@pytest.mark.torch
@pytest.mark.parametrize("keep", [0.5, 0.999])
def test_a_truncated_tar_is_named_when_the_trainer_reads_it(crops, tmp_path, keep):
    require("torch", "pip install -e '.[train]'")
    from xsection_toolkit.trainer.data import ShardDataset

    out = tmp_path / "wds"
    shutil.copytree(crops[1], out)
    victim = out / "shard-000001.tar"
    data = victim.read_bytes()
    victim.write_bytes(data[:int(len(data) * keep)])
    with pytest.raises(spec.SpecError, match=rf"{victim}: \d+ bytes, info.json records {len(data)} \(truncated"):
        ShardDataset(out, "train")


@pytest.mark.torch
def test_tars_without_info_json_are_an_unfinished_export(crops, tmp_path):
    require("torch", "pip install -e '.[train]'")
    from xsection_toolkit.trainer.data import ShardDataset

    out = tmp_path / "wds"
    shutil.copytree(crops[1], out)
    (out / layout.INFO).unlink()
    with pytest.raises(spec.SpecError, match="info.json: missing; .* export did not finish"):
        ShardDataset(out, "train")


def test_the_tar_index_names_a_tar_cut_inside_a_member(crops, tmp_path):
    """A tar cut short whose recorded size was changed too (so only the tar itself can tell)."""
    out = tmp_path / "wds"
    shutil.copytree(crops[1], out)
    info = layout.read_info(out)
    victim = out / info["tars"][0]["file"]
    data = victim.read_bytes()
    victim.write_bytes(data[:len(data) // 2])
    entry = {**info["tars"][0], "size": len(data) // 2}
    with pytest.raises(spec.SpecError, match=rf"{victim}: (member .* \(truncated\)|not a readable tar|\d+ samples)"):
        layout.index_tar(victim, entry)


@pytest.mark.torch
def test_evaluation_finds_the_held_out_splits_of_an_exported_folder(crops):
    require("torch", "pip install -e '.[train]'")
    from xsection_toolkit.trainer.evaluate import present_splits

    assert present_splits([crops[0]]) == present_splits([crops[1]]) == ["val"]


# -- output.format: webdataset, a run that leaves tars ------------------------------------------------------------
def test_output_format_is_in_the_schema_with_its_default_and_out_of_the_config_hash():
    from xsection_toolkit.dataset_spec.config import SCHEMA_PATH, ConfigError, load_config
    from xsection_toolkit.pipelines.synthetic import _hashed_config

    schema = json.loads(SCHEMA_PATH.read_text())["properties"]["output"]["properties"]["format"]
    assert schema["default"] == export.DEFAULT_OUTPUT_FORMAT and tuple(schema["enum"]) == export.OUTPUT_FORMATS
    plain = load_config(None)
    assert "output" not in plain and export.output_format(plain) == "hdf5"  # configs without it are as before
    for fmt in export.OUTPUT_FORMATS:  # the format adds an export of the same shards: the samples are unchanged
        cfg = load_config(None, {"output": {"format": fmt}})
        assert export.output_format(cfg) == fmt
        assert spec.config_hash(_hashed_config(cfg)) == spec.config_hash(_hashed_config(plain))
    with pytest.raises(ConfigError, match="output"):
        load_config(None, {"output": {"format": "tfrecord"}})
    with pytest.raises(ConfigError, match="output"):
        load_config(None, {"output": {"format": "webdataset", "shards": 3}})


@pytest.fixture(scope="module")
def run_wds(renderer, tmp_path_factory):
    """A 3-sample run (2 shards) with ``output.format: webdataset``: first shard 0 alone (incomplete), then the rest.

    Returns (out folder, report of the partial run, report of the completing run)."""
    from xsection_toolkit.dataset_spec.config import load_config
    from xsection_toolkit.pipelines import synthetic

    config = load_config(None, {"objects": {"type": "embedded", "names": ["sugar_box"]}, "views_per_object": 3,
                                "validation_fraction": 0.0,
                                "samples_per_shard": 2, "image": {"width": 160, "height": 120},
                                "render": {"samples": 1, "denoise": False},
                                "background": {"type": "procedural", "count": 2},
                                "output": {"format": "webdataset"}})
    out = tmp_path_factory.mktemp("run-wds") / "ds"
    partial = synthetic.run(config, out, shards=[0], progress=False, renderer=renderer)
    partial_state = {"exported": (out / export.RUN_EXPORT_DIR).exists(),
                     "manifest": json.loads((out / spec.MANIFEST).read_text())}
    complete = synthetic.run(config, out, progress=False, renderer=renderer)
    return config, out, partial, partial_state, complete


def test_a_run_with_output_webdataset_leaves_tars_equal_to_its_hdf5_shards(run_wds):
    _, out, partial, partial_state, report = run_wds
    # Nothing is exported while shards are missing; the run that completes the dataset exports it.
    assert partial["webdataset"] is None and not partial_state["exported"]
    assert "webdataset" not in partial_state["manifest"]
    assert report["complete"] and report["num_samples"] == 3
    tar_dir = out / export.RUN_EXPORT_DIR
    manifest = spec.read_manifest(out)
    record = manifest["webdataset"]
    assert record == report["webdataset"]
    assert record["path"] == export.RUN_EXPORT_DIR and record["num_samples"] == 3 and record["tars"] == 1
    assert record["info_sha256"] == spec.sha256_file(tar_dir / layout.INFO)
    samples = list(wds.WebDataset(tars(tar_dir), shardshuffle=False).decode())
    assert len(samples) == 3
    assert sorted(json.loads((tar_dir / layout.KEY_TO_SHARD).read_text())) == sorted(s["__key__"] for s in samples)
    handles = {p.name: h5py.File(p, "r") for p in spec.shard_paths(out)}
    try:
        for s in samples:
            want = spec.read_sample(handles[s["json"]["source"]["file"]], s["json"]["source"]["row"])
            for f in layout.array_fields(want):
                got = s[layout.member_suffix(f.name)]
                assert got.dtype == np.dtype(f.dtype) and np.array_equal(got, want[f.name], equal_nan=True), f.name
            assert s["json"]["object_name"] == "sugar_box"
        assert sorted(int(s["sample_index.npy"]) for s in samples) == [0, 1, 2]
    finally:
        for h in handles.values():
            h.close()
    info = layout.read_info(tar_dir)
    assert info["config_hash"] == manifest["config_hash"]
    assert not list(tar_dir.glob("*.tmp-*"))


def test_a_rerun_keeps_an_intact_export_and_replaces_a_broken_one(run_wds, renderer):
    from xsection_toolkit.pipelines import synthetic

    config, out, _, _, _ = run_wds
    tar = out / export.RUN_EXPORT_DIR / layout.tar_name(0)
    before = (tar.stat().st_mtime_ns, tar.read_bytes())
    again = synthetic.run(config, out, progress=False, renderer=renderer)
    assert again["items_rendered"] == 0 and again["webdataset"]["num_samples"] == 3
    assert tar.stat().st_mtime_ns == before[0]  # intact and made from these shards: kept as it is
    tar.write_bytes(before[1][:len(before[1]) // 2])  # a tar cut short after the run
    fixed = synthetic.run(config, out, progress=False, renderer=renderer)
    assert fixed["items_rendered"] == 0 and tar.read_bytes() == before[1]  # exported again, byte for byte
    assert spec.read_manifest(out)["webdataset"]["info_sha256"] == spec.sha256_file(tar.parent / layout.INFO)
