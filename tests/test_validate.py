"""The validator, field by field: each check it claims is shown to fire on exactly the corruption it is for.

Datasets are small real shard folders (analytic ellipsoid crops written with ``write_shard``), so no Blender is
needed. Each test corrupts one thing, re-seals the manifest's sha256 where the content check (not the checksum) is
what must catch it, and asserts the exact report line.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.pipelines import validate as validator
from xsection_toolkit.pipelines.validate import validate_dataset
from xsection_toolkit.trainer.toydata import write_toy_dataset

W, H, N = 16, 12, 3  # crop size and samples per shard
ROW = 1  # the corrupted sample


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    root = write_toy_dataset(tmp_path_factory.mktemp("pristine") / "ds", num_shards=2, per_shard=N, val_every=2,
                             width=W, height=H)
    for path in spec.shard_paths(root):
        with h5py.File(path, "a") as h5:
            h5.attrs["num_items"] = N  # the shard engine's attribute; the toy writer has no engine behind it
    manifest = spec.read_manifest(root)
    for e in manifest["shards"]:
        e["sha256"] = spec.sha256_file(root / spec.SHARD_DIR / e["file"])
    manifest["num_samples"] = sum(e["num_samples"] for e in manifest["shards"])  # as the shard engine writes it
    spec.write_json_atomic(root / spec.MANIFEST, manifest)
    return root


@pytest.fixture
def ds(pristine, tmp_path) -> Path:
    root = tmp_path / "ds"
    shutil.copytree(pristine, root)
    return root


def shard(root: Path, k: int = 1) -> Path:
    return root / spec.SHARD_DIR / spec.shard_name(k)


def manifest(root: Path) -> dict:
    return json.loads((root / spec.MANIFEST).read_text())


def save_manifest(root: Path, m: dict) -> None:
    (root / spec.MANIFEST).write_text(json.dumps(m))


def reseal(root: Path) -> None:
    """Recompute the shards' content checksums and the manifest's file checksums, so only the check under test
    can catch a corruption (the checksums have tests of their own)."""
    m = manifest(root)
    for e in m["shards"]:
        path = root / spec.SHARD_DIR / e["file"]
        with h5py.File(path, "a") as h5:
            if "field_sha256" in h5.attrs and "content_sha256" in h5.attrs:  # a test may delete them on purpose
                digests = json.loads(h5.attrs["field_sha256"])
                for f in spec.ALL_FIELDS:
                    if f.name in h5 and f.name in digests:
                        digests[f.name] = spec.field_digest(f, h5[f.name][()])
                h5.attrs["field_sha256"] = json.dumps(digests, sort_keys=True)
                h5.attrs["content_sha256"] = spec.content_digest(digests)
        e["sha256"] = spec.sha256_file(path)
    save_manifest(root, m)


def replace_dataset(path: Path, name: str, data) -> None:
    with h5py.File(path, "a") as h5:
        del h5[name]
        h5.create_dataset(name, data=data)


def read(path: Path, name: str) -> np.ndarray:
    with h5py.File(path, "r") as h5:
        return h5[name][()]


def problems_after(root: Path, **kw) -> list[str]:
    report = validate_dataset(root, **kw)
    assert not report.ok
    return report.problems


NUMERIC = [f for f in spec.FIELDS if f.dtype != "json"]
WRONG_DTYPE = {"uint8": "uint16", "float32": "float64", "float64": "float32", "int32": "int64", "int64": "int32"}


def test_pristine_dataset_is_clean(pristine):
    report = validate_dataset(pristine)
    assert report.ok and not report.warnings, (report.problems, report.warnings)
    assert (report.shards, report.samples) == (2, 2 * N)


@pytest.mark.parametrize("name", [f.name for f in spec.FIELDS])
def test_missing_field(ds, name):
    with h5py.File(shard(ds), "a") as h5:
        del h5[name]
    reseal(ds)
    assert problems_after(ds) == [f"{shard(ds)}: missing dataset '{name}'"]


@pytest.mark.parametrize("f", NUMERIC, ids=lambda f: f.name)
def test_wrong_shape(ds, f):
    data = read(shard(ds), f.name)
    bad = data[..., :-1] if data.ndim > 1 else data[:-1]  # one column (or one sample) short
    replace_dataset(shard(ds), f.name, bad)
    reseal(ds)
    want = (N, *spec.field_shape(f, W, H))
    got = problems_after(ds)
    if f.name == "split":  # one sample short also breaks the split counts
        assert len(got) == 2 and got[1].startswith(f"{shard(ds)}: split counts ")
        got = got[:1]
    assert got == [f"{shard(ds)}: '{f.name}' has shape {bad.shape}, spec says {want}"]


def test_wrong_shape_of_the_json_field(ds):
    data = read(shard(ds), "params")
    with h5py.File(shard(ds), "a") as h5:
        del h5["params"]
        h5.create_dataset("params", data=data[:-1], dtype=h5py.string_dtype())
    reseal(ds)
    assert problems_after(ds) == [f"{shard(ds)}: 'params' has shape ({N - 1},), expected ({N},)"]


@pytest.mark.parametrize("f", NUMERIC, ids=lambda f: f.name)
def test_wrong_dtype(ds, f):
    wrong = WRONG_DTYPE[f.dtype]
    replace_dataset(shard(ds), f.name, read(shard(ds), f.name).astype(wrong))
    reseal(ds)
    assert problems_after(ds) == [f"{shard(ds)}: '{f.name}' has dtype {wrong}, spec says {f.dtype}"]


FLOATS = [f for f in NUMERIC if np.dtype(f.dtype).kind == "f"]


@pytest.mark.parametrize("f", FLOATS, ids=lambda f: f.name)
@pytest.mark.parametrize("value", [np.nan, np.inf], ids=["nan", "inf"])
def test_nan_and_inf(ds, f, value):
    data = read(shard(ds), f.name)
    data.reshape(N, -1)[ROW, 0] = value  # a view: sets the first element of sample ROW
    replace_dataset(shard(ds), f.name, data)
    reseal(ds)
    if f.name in ("align_median_m", "align_p90_m") and np.isnan(value):
        assert validate_dataset(ds).ok  # NaN is this field's "not measured" (synthetic data)
        return
    assert problems_after(ds) == [f"{shard(ds)}: '{f.name}' has NaN/inf in samples [{ROW}]"]


def _out_of_range(f, side):
    bound = f.low if side == "low" else f.high
    if bound is None:
        return None
    value = bound - 1 if side == "low" else bound + 1
    if np.dtype(f.dtype).kind == "u" and value < 0:
        return None  # unsigned: nothing below 0 can be stored
    return value


RANGES = [(f, side) for f in NUMERIC for side in ("low", "high") if _out_of_range(f, side) is not None]


def test_every_declared_range_is_exercised():
    declared = {(f.name, side) for f in NUMERIC for side in ("low", "high")
                if (f.low if side == "low" else f.high) is not None
                and not (side == "low" and np.dtype(f.dtype).kind == "u" and f.low == 0)}
    assert declared == {(f.name, side) for f, side in RANGES} and len(RANGES) == 13


@pytest.mark.parametrize("f, side", RANGES, ids=lambda x: x.name if isinstance(x, spec.Field) else x)
def test_value_out_of_range(ds, f, side):
    data = read(shard(ds), f.name)
    value = _out_of_range(f, side)
    data.reshape(N, -1)[ROW, 0] = value  # a view: sets the first element of sample ROW
    replace_dataset(shard(ds), f.name, data)
    reseal(ds)
    got = problems_after(ds)
    if side == "low":
        want = f"{shard(ds)}: '{f.name}' below {f.low} in samples [{ROW}] (min {data.min()})"
    else:
        want = f"{shard(ds)}: '{f.name}' above {f.high} in samples [{ROW}] (max {data.max()})"
    assert want in got
    if f.name == "split":  # an out-of-range split code also breaks the split counts
        got = [p for p in got if "split counts" not in p]
    assert got == [want]


def test_object_id_beyond_the_manifest_objects(ds):
    data = read(shard(ds), "object_id")
    data[ROW] = 3
    replace_dataset(shard(ds), "object_id", data)
    reseal(ds)
    assert problems_after(ds) == [f"{shard(ds)}: 'object_id' 3 but the manifest lists 1 objects"]


def test_object_id_equal_to_the_number_of_objects(ds):
    """Ids run 0 .. n_objects - 1: the first id past the end is the bound an off-by-one check lets through."""
    n_objects = len(manifest(ds)["object_names"])
    data = read(shard(ds), "object_id")
    data[ROW] = n_objects
    replace_dataset(shard(ds), "object_id", data)
    reseal(ds)
    assert problems_after(ds) == [f"{shard(ds)}: 'object_id' {n_objects} but the manifest lists {n_objects} objects"]


def test_split_counts_differ_from_the_manifest(ds):
    data = read(shard(ds), "split")
    data[:] = 0
    replace_dataset(shard(ds), "split", data)
    reseal(ds)
    listed = manifest(ds)["shards"][1]["splits"]
    assert listed["val"] > 0
    assert problems_after(ds) == [f"{shard(ds)}: split counts {{'train': {N}, 'val': 0}}, manifest says {listed}"]


def test_manifest_split_counts_edited(ds):
    m = manifest(ds)
    actual = m["shards"][0]["splits"]
    m["shards"][0]["splits"] = {"train": N, "val": 0}
    save_manifest(ds, m)
    assert actual != {"train": N, "val": 0}
    assert problems_after(ds) == [f"{shard(ds, 0)}: split counts {actual}, manifest says {{'train': {N}, 'val': 0}}"]


def test_shard_sample_count_differs_from_the_manifest(ds):
    m = manifest(ds)
    m["shards"][1]["num_samples"] = N + 2
    save_manifest(ds, m)
    assert problems_after(ds) == [f"{shard(ds)}: attribute num_samples={N}, manifest says {N + 2}",
                                  f"{ds / spec.MANIFEST}: num_samples={2 * N}, its shards hold {2 * N + 2}"]


def test_num_samples_attribute_differs_from_the_data(ds):
    with h5py.File(shard(ds), "a") as h5:
        h5.attrs["num_samples"] = N - 1
    m = manifest(ds)
    m["shards"][1]["num_samples"] = N - 1
    m["num_samples"] = 2 * N - 1
    save_manifest(ds, m)
    reseal(ds)
    got = problems_after(ds)
    # Every field's leading axis now disagrees with the attribute; each is named.
    assert f"{shard(ds)}: 'depth' has shape {(N, H, W)}, spec says {(N - 1, H, W)}" in got
    assert f"{shard(ds)}: 'params' has shape ({N},), expected ({N - 1},)" in got
    assert len(got) == len(spec.FIELDS)


def test_manifest_total_differs_from_the_shards(ds):
    m = manifest(ds)
    m["num_samples"] = 2 * N + 5
    save_manifest(ds, m)
    assert problems_after(ds) == [f"{ds / spec.MANIFEST}: num_samples={2 * N + 5}, its shards hold {2 * N}"]


def test_checksum_mismatch(ds):
    data = read(shard(ds), "thickness")
    v, u = np.argwhere(read(shard(ds), "mask")[ROW] > 0)[0]
    data[ROW, v, u] += 0.001  # valid values on the object: only the checksums can tell
    replace_dataset(shard(ds), "thickness", data)
    assert problems_after(ds) == [f"{shard(ds)}: sha256 differs from the manifest (file changed or corrupt)",
                                  f"{shard(ds)}: 'thickness': data differ from the content checksum written with the "
                                  f"shard (changed or corrupt)"]
    assert validate_dataset(ds, checksums=False).ok


def test_truncated_file(ds):
    path = shard(ds)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    got = problems_after(ds)
    assert got[0] == f"{path}: sha256 differs from the manifest (file changed or corrupt)"
    assert len(got) == 2 and got[1].startswith(f"{path}: not a readable HDF5 file (")
    got = problems_after(ds, checksums=False)
    assert len(got) == 1 and got[0].startswith(f"{path}: not a readable HDF5 file (")


def test_listed_shard_missing(ds):
    shard(ds).unlink()
    assert problems_after(ds) == [f"{shard(ds)}: listed in the manifest but missing"]


@pytest.mark.parametrize("attr", list(spec.FILE_ATTRS))
def test_missing_file_attribute(ds, attr):
    with h5py.File(shard(ds), "a") as h5:
        del h5.attrs[attr]
    reseal(ds)
    got = problems_after(ds)
    assert f"{shard(ds)}: missing file attribute '{attr}'" in got
    if attr == "spec_version":
        assert f"{shard(ds)}: attribute spec_version=None" in got


def test_wrong_spec_version_attribute(ds):
    with h5py.File(shard(ds), "a") as h5:
        h5.attrs["spec_version"] = spec.SPEC_VERSION + 1
    reseal(ds)
    assert problems_after(ds) == [f"{shard(ds)}: attribute spec_version={spec.SPEC_VERSION + 1}"]


def test_manifest_problems_stop_with_one_line(ds):
    (ds / spec.MANIFEST).write_text("{ not json")
    got = problems_after(ds)
    assert len(got) == 1 and got[0].startswith(f"{ds / spec.MANIFEST}: invalid JSON")
    save_manifest(ds, {})
    assert problems_after(ds) == [f"{ds / spec.MANIFEST}: missing field 'spec_version'"]
    (ds / spec.MANIFEST).unlink()
    assert problems_after(ds)[0].startswith(f"{ds / spec.MANIFEST}: no manifest")


def test_leftovers_are_warnings(ds):
    shutil.copy(shard(ds), ds / spec.SHARD_DIR / spec.shard_name(7))
    (ds / spec.SHARD_DIR / (spec.shard_name(2) + ".tmp-123")).write_bytes(b"partial")
    report = validate_dataset(ds)
    assert report.ok
    assert report.warnings == [
        f"{ds / spec.SHARD_DIR}: shards not in the manifest (rerun to finish): ['{spec.shard_name(7)}']",
        f"{ds / spec.SHARD_DIR}: temporary files of an interrupted run: ['{spec.shard_name(2)}.tmp-123']"]


def test_all_problems_are_reported_not_only_the_first(ds):
    depth = read(shard(ds, 0), "depth")
    depth[0, 0, 0] = -1.0
    replace_dataset(shard(ds, 0), "depth", depth)
    mask = read(shard(ds), "mask")
    mask[2, 0, 0] = 5
    replace_dataset(shard(ds), "mask", mask)
    reseal(ds)
    assert problems_after(ds) == [f"{shard(ds, 0)}: 'depth' below 0.0 in samples [0] (min -1.0)",
                                  f"{shard(ds)}: 'mask' above 1 in samples [2] (max 5)"]


def test_validate_command_prints_the_lines_and_fails(ds, capsys):
    mask = read(shard(ds), "mask")
    mask[ROW, 0, 0] = 2
    replace_dataset(shard(ds), "mask", mask)
    reseal(ds)

    class Args:
        dataset, no_checksums = str(ds), False

    assert validator.cli_run(Args()) == 1
    out = capsys.readouterr().out.splitlines()
    assert out == [f"problem: {shard(ds)}: 'mask' above 1 in samples [{ROW}] (max 2)",
                   f"{ds}: INVALID (1 problems): 2 shards, {2 * N} samples checked"]


# -- the optional fields of cluttered, multi-layer shards (amodal_mask, occluded_fraction, layers) --------------

CW, CH = 48, 36  # big enough that the occluder hides a measurable part of the target


def _sealed(root: Path) -> Path:
    for path in spec.shard_paths(root):
        with h5py.File(path, "a") as h5:
            h5.attrs["num_items"] = int(h5.attrs["num_samples"])
    m = spec.read_manifest(root)
    for e in m["shards"]:
        e["sha256"] = spec.sha256_file(root / spec.SHARD_DIR / e["file"])
    spec.write_json_atomic(root / spec.MANIFEST, m)
    return root


@pytest.fixture(scope="module")
def cluttered_pristine(tmp_path_factory) -> Path:
    return _sealed(write_toy_dataset(tmp_path_factory.mktemp("cluttered") / "ds", num_shards=1, per_shard=6,
                                     val_every=0, width=CW, height=CH, occluder=True, layers=3))


@pytest.fixture
def cds(cluttered_pristine, tmp_path) -> Path:
    root = tmp_path / "cds"
    shutil.copytree(cluttered_pristine, root)
    return root


def _most_occluded(root: Path) -> int:
    return int(np.argmax(read(shard(root, 0), "occluded_fraction")))


def test_cluttered_pristine_dataset_is_clean_and_really_occluded(cluttered_pristine):
    report = validate_dataset(cluttered_pristine)
    assert report.ok and not report.warnings, (report.problems, report.warnings)
    occ = read(shard(cluttered_pristine, 0), "occluded_fraction")
    assert occ.max() > 0.1 and read(shard(cluttered_pristine, 0), "layers").shape == (6, 3, 2, CH, CW)


def test_mask_outside_the_amodal_mask(cds):
    row = _most_occluded(cds)
    amodal = read(shard(cds, 0), "amodal_mask")
    v, u = np.argwhere(read(shard(cds, 0), "mask")[row] > 0)[0]
    amodal[row, v, u] = 0
    replace_dataset(shard(cds, 0), "amodal_mask", amodal)
    reseal(cds)
    assert problems_after(cds) == [f"{shard(cds, 0)}: 'mask' 1 where 'amodal_mask' is 0 in samples [{row}] (1 px)"]


def test_occluded_fraction_inconsistent_with_the_masks(cds):
    row = _most_occluded(cds)
    occ = read(shard(cds, 0), "occluded_fraction")
    stored = float(occ[row])
    occ[row] = 0.0  # in range, but the crop's masks say otherwise
    replace_dataset(shard(cds, 0), "occluded_fraction", occ)
    reseal(cds)
    got = problems_after(cds)
    assert len(got) == 1 and got[0].startswith(
        f"{shard(cds, 0)}: 'occluded_fraction' differs from 1 - mask / amodal_mask by more than "
        f"{validator.OCCLUSION_TOLERANCE} in samples [{row}]"), got
    assert f"{stored:.2f}" in got[0]


def test_occluded_fraction_without_amodal_mask(cds):
    with h5py.File(shard(cds, 0), "a") as h5:
        del h5["amodal_mask"]
        digests = json.loads(h5.attrs["field_sha256"])
        del digests["amodal_mask"]
        h5.attrs["field_sha256"] = json.dumps(digests, sort_keys=True)
        h5.attrs["content_sha256"] = spec.content_digest(digests)
    reseal(cds)
    assert problems_after(cds) == [f"{shard(cds, 0)}: 'occluded_fraction' without 'amodal_mask' (written together)"]


def _two_layer_pixel(root: Path) -> tuple[int, int, int]:
    layers = read(shard(root, 0), "layers")
    row, v, u = np.argwhere(layers[:, 1, 1] > 0)[0]
    return int(row), int(v), int(u)


def test_layers_entry_after_exit(cds):
    layers = read(shard(cds, 0), "layers")
    row, v, u = _two_layer_pixel(cds)
    layers[row, 1, :, v, u] = layers[row, 1, ::-1, v, u]
    replace_dataset(shard(cds, 0), "layers", layers)
    reseal(cds)
    assert problems_after(cds) == [f"{shard(cds, 0)}: 'layers' entry > exit in samples [{row}] (1 intervals)"]


def test_layers_overlapping(cds):
    layers = read(shard(cds, 0), "layers")
    row, v, u = _two_layer_pixel(cds)
    layers[row, 0, 1, v, u] = layers[row, 1, 0, v, u] + 0.001  # layer 0 exits inside layer 1
    replace_dataset(shard(cds, 0), "layers", layers)
    reseal(cds)
    assert problems_after(cds) == [f"{shard(cds, 0)}: 'layers' intervals out of order or overlapping in samples "
                                   f"[{row}] (1 px)"]


def test_layers_interval_after_an_empty_one(cds):
    layers = read(shard(cds, 0), "layers")
    row = 0
    v, u = np.argwhere(layers[row, 0, 1] == 0)[0]
    layers[row, 2, :, v, u] = (3.0, 3.1)  # a third interval where there is no first one
    replace_dataset(shard(cds, 0), "layers", layers)
    reseal(cds)
    assert problems_after(cds) == [f"{shard(cds, 0)}: 'layers' interval after an empty one (zeros must follow the "
                                   f"last) in samples [{row}] (1 px)"]


def test_layer_zero_disagrees_with_depth_and_thickness(cds):
    layers = read(shard(cds, 0), "layers")
    mask = read(shard(cds, 0), "mask") > 0
    row = 2
    layers[row, 0][:, mask[row]] += 0.02  # the first interval 2 cm behind the depth
    replace_dataset(shard(cds, 0), "layers", layers)
    reseal(cds)
    got = problems_after(cds)
    assert len(got) == 1 and got[0].startswith(
        f"{shard(cds, 0)}: 'layers' layer 0 differs from 'depth' / 'depth' + 'thickness' on the mask by more than "
        f"{validator.LAYER_TOLERANCE_M * 1000:g} mm (median) in samples [{row}]"), got


def test_layer_zero_missing_on_the_mask(cds):
    layers = read(shard(cds, 0), "layers")
    mask = read(shard(cds, 0), "mask") > 0
    row = 1
    layers[row][:, :, mask[row]] = 0.0
    replace_dataset(shard(cds, 0), "layers", layers)
    reseal(cds)
    got = problems_after(cds)
    assert got == [f"{shard(cds, 0)}: 'layers' no interval on more than {validator.MAX_THICKNESS_GAP:.0%} of the "
                   f"mask in samples [{row}] (worst 100%)"]


def test_optional_field_ranges(cds):
    occ = read(shard(cds, 0), "occluded_fraction")
    occ[1] = 1.5
    replace_dataset(shard(cds, 0), "occluded_fraction", occ)
    reseal(cds)
    assert f"{shard(cds, 0)}: 'occluded_fraction' above 1.0 in samples [1] (max 1.5)" in problems_after(cds)


def test_layer_zero_longer_than_thickness_on_a_quarter_of_the_mask(cds):
    """Overlapping shells: layer 0 runs to the union's exit, thickness stops at the first inner back face, on a
    quarter of the mask; the median of the disagreement stays 0, its 99th percentile does not."""
    layers = read(shard(cds, 0), "layers")
    thickness = read(shard(cds, 0), "thickness")
    mask = read(shard(cds, 0), "mask") > 0
    row = 3
    v, u = np.nonzero(mask[row] & (thickness[row] > 0))
    quarter = np.arange(len(v)) % 4 == 0
    layers[row, 0, 1, v[quarter], u[quarter]] += 0.03
    assert 0.24 < quarter.mean() < 0.26
    replace_dataset(shard(cds, 0), "layers", layers)
    reseal(cds)
    got = problems_after(cds)
    assert got == [f"{shard(cds, 0)}: 'layers' layer 0 length (exit - entry) differs from 'thickness' by more than "
                   f"{validator.LAYER_TOLERANCE_M * 1000:g} mm on more than 1 % of the mask (99th percentile) in "
                   f"samples [{row}] (worst 30.0 mm)"], got
