"""Hostile files, interrupts and mistakes: a shard copied over another, a manifest pointing outside its dataset,
configs with duplicate keys, alias bombs or impossible sizes, predictions missing for some frames.

No Blender: the shard engine runs a job of analytic ellipsoid crops (the toy trainer data) through a stand-in
renderer, and the fusion sequence is rendered analytically.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.dataset_spec.config import ConfigError, load_config
from xsection_toolkit.pipelines import engine
from xsection_toolkit.pipelines.validate import validate_dataset
from xsection_toolkit.trainer.toydata import _sample_record, ellipsoid_crop

W, H, N = 16, 12, 3  # crop size and samples per shard
SHARDS = 3


class FakeRenderer:
    """What the engine asks of a renderer when the job renders analytically."""

    blender_version = "none (analytic)"
    render_device = {"type": "CPU", "name": "analytic"}


class ToyJob:
    """A shard job of ellipsoid crops: shard ``k`` holds samples ``k * N .. k * N + N - 1``."""

    source = "synthetic"
    crop_size = (W, H)
    threads = 1
    device = "cpu"

    def __init__(self, seed: int = 0):
        self.seed = seed
        self.config_hash = spec.config_hash({"toy": seed})

    @property
    def num_shards(self) -> int:
        return SHARDS

    def shard_items(self, shard: int) -> range:
        return range(shard * N, (shard + 1) * N)

    def render_item(self, renderer, item: int, stats: dict) -> list[dict]:
        crop = ellipsoid_crop(np.random.default_rng(item), W, H)
        return [_sample_record(crop, item, item, 0, W, H)]

    def shard_attrs(self, shard: int) -> dict:
        return {"object_names": '["ellipsoid"]'}

    def manifest_extras(self, out: Path, entries: list[dict]) -> dict:
        return {"object_names": ["ellipsoid"]}


def render(out: Path, seed: int = 0) -> dict:
    return engine.run(lambda: ToyJob(seed), out, progress=False, renderer=FakeRenderer())


def shard(root: Path, k: int) -> Path:
    return root / spec.SHARD_DIR / spec.shard_name(k)


def sample_indices(root: Path) -> list[int]:
    out = []
    for path in spec.shard_paths(root):
        with h5py.File(path, "r") as h5:
            out += h5["sample_index"][()].tolist()
    return out


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("hostile") / "ds"
    report = render(root)
    assert report["samples_rendered"] == SHARDS * N
    assert validate_dataset(root).ok, validate_dataset(root).problems
    return root


@pytest.fixture
def ds(pristine, tmp_path) -> Path:
    root = tmp_path / "ds"
    shutil.copytree(pristine, root)
    return root


# -- 1. a shard is what its name says ----------------------------------------------------------------------


def test_engine_shards_record_the_items_they_hold(pristine):
    with h5py.File(shard(pristine, 1), "r") as h5:
        assert h5.attrs["shard_index"] == 1
        assert h5.attrs["items"] == spec.items_attr(range(N, 2 * N))


def test_a_shard_copied_over_another_is_rendered_again_and_validate_names_it(ds, capsys):
    shutil.copyfile(shard(ds, 0), shard(ds, 1))
    problems = validate_dataset(ds).problems
    assert f"{shard(ds, 1)}: attribute 'shard_index' is 0, its file name says 1" in problems
    capsys.readouterr()
    report = render(ds)
    assert report["samples_rendered"] == N  # shard 1, and only shard 1, rendered again
    err = capsys.readouterr().err.splitlines()
    assert [line for line in err if line.startswith(f"{shard(ds, 1)}: attribute 'shard_index' is 0, its file name "
                                                     f"says 1; ") and line.endswith(": rendering it again")], err
    assert validate_dataset(ds).ok, validate_dataset(ds).problems
    assert sample_indices(ds) == list(range(SHARDS * N))


def test_the_manifest_never_adopts_a_copied_shard(ds):
    shutil.copyfile(shard(ds, 0), shard(ds, 1))
    manifest = engine.write_manifest(ToyJob(), ds)
    assert [e["file"] for e in manifest["shards"]] == [spec.shard_name(0), spec.shard_name(2)]


def _copy_and_forge_index(root: Path, *, drop_items: bool) -> None:
    """Copy shard 0 over shard 1 and give it shard 1's index (and, for an older shard, no ``items``)."""
    shutil.copyfile(shard(root, 0), shard(root, 1))
    with h5py.File(shard(root, 1), "a") as h5:
        h5.attrs["shard_index"] = 1
        if drop_items:
            del h5.attrs["items"]


def test_a_forged_index_is_caught_by_the_items_attribute(ds, capsys):
    _copy_and_forge_index(ds, drop_items=False)
    assert not engine.shard_is_complete(ToyJob(), ds, 1)
    m = spec.read_manifest(ds)
    m["shards"][1]["sha256"] = spec.sha256_file(shard(ds, 1))  # the checksum is not what must catch it
    spec.write_json_atomic(ds / spec.MANIFEST, m)
    problems = validate_dataset(ds).problems
    assert f"{shard(ds, 1)}: attribute 'items' {spec.items_attr(range(N))} is also the attribute of " \
           f"{shard(ds, 0)}" in problems, problems
    assert f"{shard(ds, 1)}: 'sample_index' 0 also in {shard(ds, 0)} (and 2 more samples)" in problems, problems


def test_an_older_shard_without_items_is_checked_by_its_sample_index(ds, capsys):
    _copy_and_forge_index(ds, drop_items=True)
    assert not engine.shard_is_complete(ToyJob(), ds, 1)
    report = render(ds)
    assert report["samples_rendered"] == N
    err = capsys.readouterr().err
    assert f"{shard(ds, 1)}: field 'sample_index' holds samples [0, 1, 2], shard 1 holds [3, 4, 5]: rendering it " \
           f"again" in err
    assert sample_indices(ds) == list(range(SHARDS * N))


def test_an_older_shard_without_items_is_still_current(ds):
    with h5py.File(shard(ds, 1), "a") as h5:
        del h5.attrs["items"]
    assert engine.shard_is_complete(ToyJob(), ds, 1)
    engine.write_manifest(ToyJob(), ds)
    assert validate_dataset(ds).ok, validate_dataset(ds).problems


@pytest.mark.parametrize("file", ["/etc/passwd", "../outside.h5", "../../ds/shards/shard-00000.h5",
                                  "sub/shard-00000.h5"])
def test_a_manifest_entry_outside_the_dataset_is_refused(ds, file):
    m = spec.read_manifest(ds)
    m["shards"][1]["file"] = file
    spec.write_json_atomic(ds / spec.MANIFEST, m)
    want = f"{ds / spec.MANIFEST}: shards[1]: file {file!r} is not a shard file name inside {ds / spec.SHARD_DIR}"
    assert validate_dataset(ds).problems == [want]
    with pytest.raises(spec.SpecError) as exc:
        render(ds)
    assert str(exc.value) == want


def test_a_manifest_listing_a_shard_of_another_config_is_refused(ds, tmp_path):
    other = tmp_path / "other"
    render(other, seed=1)
    shutil.copyfile(shard(other, 1), shard(ds, 1))
    m = spec.read_manifest(ds)
    m["shards"][1]["sha256"] = spec.sha256_file(shard(ds, 1))
    spec.write_json_atomic(ds / spec.MANIFEST, m)
    theirs, ours = ToyJob(1).config_hash, ToyJob(0).config_hash
    assert f"{shard(ds, 1)}: attribute 'config_hash' {theirs[:12]}... differs from the manifest's " \
           f"{ours[:12]}... (a shard of another config)" in validate_dataset(ds).problems


def test_the_engine_refuses_to_run_over_a_dataset_of_another_config(ds):
    with pytest.raises(spec.SpecError, match=r"manifest.json: config_hash .* is not this run's .*shards\[0\] "
                                             r"'shard-00000.h5'"):
        render(ds, seed=1)
    assert validate_dataset(ds).ok  # nothing was overwritten


# -- 2. strict configs ----------------------------------------------------------------------------------------


def write(tmp_path: Path, text: str, name: str = "config.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_duplicate_yaml_key_names_the_key_and_the_line(tmp_path):
    path = write(tmp_path, "views_per_object: 2\ncrop:\n  width: 64\n  height: 48\n  width: 32\n")
    with pytest.raises(ConfigError, match=rf"^{path}: duplicate key 'width' at line 5 \(first at line 3\)$"):
        load_config(path)


def test_duplicate_top_level_key(tmp_path):
    path = write(tmp_path, "seed: 1\nviews_per_object: 2\nseed: 2\n")
    with pytest.raises(ConfigError, match=rf"^{path}: duplicate key 'seed' at line 3 \(first at line 1\)$"):
        load_config(path)


def test_duplicate_json_key(tmp_path):
    path = write(tmp_path, '{"seed": 1, "seed": 2}', "config.json")
    with pytest.raises(ConfigError, match=rf"^{path}: duplicate key 'seed'"):
        load_config(path)


def test_a_few_aliases_still_load(tmp_path):
    path = write(tmp_path, "lights: {count: &n [1, 2]}\nclutter: {distractors: *n}\n")
    config = load_config(path)
    assert config["lights"]["count"] == config["clutter"]["distractors"] == [1, 2]


def test_alias_bomb_is_refused_quickly(tmp_path):
    lines = ['a0: &a0 ["x", "x", "x", "x", "x", "x", "x", "x", "x"]']
    for i in range(1, 10):
        lines.append(f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]")
    lines.append("name: *a9")
    path = write(tmp_path, "\n".join(lines) + "\n")
    t = time.perf_counter()
    with pytest.raises(ConfigError, match=rf"^{path}: .*aliases expand to more than"):
        load_config(path)
    assert time.perf_counter() - t < 2.0


def test_recursive_alias_is_refused(tmp_path):
    path = write(tmp_path, "name: &a [*a]\n")
    with pytest.raises(ConfigError, match=rf"^{path}: "):
        load_config(path)


@pytest.mark.parametrize("crop", [{"width": 128, "height": 128}, {"width": 100, "height": 96}])
def test_a_crop_that_is_not_4_by_3_is_refused(tmp_path, crop):
    path = write(tmp_path, json.dumps({"crop": crop}), "config.json")
    with pytest.raises(ConfigError, match=rf"^{path}: field 'crop': {crop['width']}x{crop['height']} is not 4:3"):
        load_config(path)
    with pytest.raises(ConfigError, match="field 'crop'"):
        load_config(None, {"crop": crop})


@pytest.mark.parametrize("changes, field", [
    ({"image": {"width": 400_000, "height": 300_000}}, "image"),
    ({"crop": {"width": 40_000, "height": 30_000}}, "crop"),
    ({"views_per_object": 10 ** 12}, "views_per_object"),
    ({"objects": {"type": "embedded", "names": ["tomato_soup_can", "mustard_bottle"]}, "views_per_object": 900_000,
      "samples_per_shard": 64}, None),
    ({"samples_per_shard": 10 ** 9}, "samples_per_shard"),
])
def test_sizes_that_cannot_fit_in_memory_are_refused(tmp_path, changes, field):
    path = write(tmp_path, json.dumps(changes), "config.json")
    if field is None:  # large but possible
        load_config(path)
        return
    with pytest.raises(ConfigError, match=rf"^{path}: field '{field}': .*(exceeds|more than)"):
        load_config(path)


def test_the_shipped_configs_parse_as_before():
    import yaml

    from xsection_toolkit.dataset_spec.config import parse_config_text

    root = Path(__file__).resolve().parents[1] / "configs"
    paths = sorted(root.glob("*.yaml"))
    assert paths
    for path in paths:
        assert parse_config_text(path.read_text(), True) == yaml.safe_load(path.read_text()), path
    for name in ("default", "paper", "learning", "learning-large", "clutter"):
        load_config(root / f"{name}.yaml")


# -- 3. predictions paired with frames by name ----------------------------------------------------------------


def analytic_sequence(root: Path, frames: int = 4) -> Path:
    """A sequence folder of one box seen from an orbit, as the tabletop pipeline writes it."""
    import trimesh

    from xsection_toolkit.dataset_spec.sequence import DESCRIPTION, FRAMES_DIR
    from xsection_toolkit.fusion import synthetic as analytic

    half = (0.03, 0.02, 0.025)
    mesh = root / "box.ply"
    root.mkdir(parents=True, exist_ok=True)
    trimesh.creation.box(extents=[2 * h for h in half]).export(mesh)
    K = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    (root / DESCRIPTION).write_text(json.dumps({"objects": [{"name": "box", "mesh": str(mesh), "instance": 1,
                                                              "world_from_object": np.eye(4).tolist()}]}))
    (root / FRAMES_DIR).mkdir()
    for i, pose in enumerate(analytic.orbit_poses((0, 0, 0), 0.3, frames, elevation_deg=35.0)):
        f = analytic.render(K, 64, 48, pose, boxes=[analytic.Box(half)])
        hit = f.depth > 0
        np.savez(root / FRAMES_DIR / f"{i:06d}.npz", depth=f.depth.astype(np.float32),
                 thickness=f.thickness.astype(np.float32), instance=hit.astype(np.int32), K=K,
                 world_from_camera=pose)
    return root


def predict_gt(sequence: Path, out: Path) -> Path:
    """Predictions named by their frame's stem, as ``xsection predict`` writes them; each is the frame's own
    ground-truth thickness, so a correct pairing fuses exactly what the GT method fuses."""
    out.mkdir(parents=True)
    for f in sorted((sequence / "frames").glob("*.npz")):
        with np.load(f) as z:
            np.savez(out / f"{f.stem}.npz", thickness=z["thickness"])
    return out


def test_a_missing_frame_shifts_no_prediction(tmp_path, capsys):
    from xsection_toolkit.experiments.fusion_eval import evaluate_sequence

    seq = analytic_sequence(tmp_path / "seq")
    pred = predict_gt(seq, tmp_path / "pred")
    (seq / "frames" / "000001.npz").unlink()
    result = evaluate_sequence(seq, tmp_path / "report", pred, frames=10, progress=False)
    assert result["table"]["Ours (predicted)"] == result["table"]["Ours (GT thickness)"]
    assert result["predictions"] == {"paired": 3, "frames_without_prediction": [],
                                     "predictions_without_frame": ["000001"]}
    assert f"{pred / '000001.npz'}: no frame 000001 in {seq / 'frames'}: prediction skipped" in capsys.readouterr().err


def test_a_missing_prediction_is_a_counted_skip(tmp_path, capsys):
    from xsection_toolkit.experiments.fusion_eval import evaluate_sequence

    seq = analytic_sequence(tmp_path / "seq")
    pred = predict_gt(seq, tmp_path / "pred")
    (pred / "000002.npz").unlink()
    result = evaluate_sequence(seq, tmp_path / "report", pred, frames=10, progress=False)
    assert result["predictions"] == {"paired": 3, "frames_without_prediction": ["000002"],
                                     "predictions_without_frame": []}
    assert f"{seq / 'frames' / '000002.npz'}: no prediction {pred / '000002.npz'}: frame skipped for the " \
           f"predicted methods" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="000002"):
        evaluate_sequence(seq, tmp_path / "strict", pred, frames=10, progress=False, strict=True)
