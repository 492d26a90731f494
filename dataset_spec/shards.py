"""The shard layout (spec version 1): one definition used by the writer, the validator and every reader.

A dataset is a folder::

    DIR/
      manifest.json          # written last; lists complete shards only
      shards/shard-00000.h5  # N samples each, written to a temporary name and renamed when complete
      previews/ ...          # optional

Every shard holds the datasets in :data:`FIELDS` with a leading sample axis ``N`` (and those of
:data:`OPTIONAL_FIELDS` that its pipeline produces: all samples of a shard have them or none), chunked one sample
per chunk and LZF-compressed (LZF decompresses about 3x faster than gzip, which keeps data loading off
the critical path of training), plus the file attributes in :data:`FILE_ATTRS`. ``SPEC.md`` beside this
file is the human-readable version of the same tables.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from xsection_toolkit.dataset_spec.crop import CROP_SIZE
from xsection_toolkit.dataset_spec.files import atomic_write, write_text_atomic

SPEC_VERSION = 1
SHARD_DIR = "shards"
MANIFEST = "manifest.json"
# "test_objects": every view of an object held out of training and validation (config ``holdout_objects``),
# so a model can be measured on shapes it never saw, beside the held-out views of the objects it did see.
SPLITS = ("train", "val", "test_objects")
#: The integer a shard's ``split`` field stores for each split name (its position in :data:`SPLITS`).
SPLIT_CODE = {name: code for code, name in enumerate(SPLITS)}


@dataclass(frozen=True)
class Field:
    """One per-sample dataset: ``shape`` is the per-sample shape, with ``"H"``/``"W"`` for the crop size and
    ``"L"`` for the number of layers (the shard's own, read from the data)."""

    name: str
    dtype: str
    shape: tuple
    unit: str
    doc: str
    low: float | None = None
    high: float | None = None
    image: bool = False


FIELDS: tuple[Field, ...] = (
    Field("rgb", "uint8", ("H", "W", 3), "sRGB", "composited colour crop, straight alpha already applied", image=True),
    Field("depth", "float32", ("H", "W"), "m", "composited planar depth crop, 0 = missing; resampled per region (object pixels from object pixels, background from background), so no pixel lies between the two", 0.0, 100.0, image=True),
    Field("mask", "uint8", ("H", "W"), "bool", "silhouette of the object (1) in the crop: bilinear coverage >= 0.5", 0, 1, image=True),
    Field("thickness", "float32", ("H", "W"), "m", "cross-sectional thickness z_exit - z_entry, resampled over object pixels only; exactly 0 where mask = 0", 0.0, 10.0, image=True),
    Field("object_id", "int32", (), "", "index of the object in the manifest's object list", 0),
    Field("crop_box", "float64", (4,), "px", "x0, y0, x1, y1 of the crop in full-frame pixel-corner coordinates (frame = [0, 0, W, H])"),
    Field("K", "float64", (3, 3), "px", "full-frame intrinsics (OpenCV, pixel centres at integers)"),
    Field("image_size", "int32", (2,), "px", "full-frame width, height"),
    Field("world_from_camera", "float64", (4, 4), "m", "camera pose, OpenCV axes"),
    Field("world_from_object", "float64", (4, 4), "m", "object pose"),
    Field("background_id", "int32", (), "", "index of the background frame in its source (-1 = none)", -1),
    Field("seed", "int64", (), "", "per-sample seed of the plan", 0),
    Field("sample_index", "int64", (), "", "global index of the sample in the dataset", 0),
    Field("split", "uint8", (), "", "0 = train, 1 = val (held-out views), 2 = test_objects (held-out objects)", 0, 2),
    Field("visible_px", "int32", (), "px", "object pixels in the full frame before cropping", 0),
    Field("sequence", "int32", (), "", "source video (real data), -1 for synthetic", -1),
    Field("frame", "int32", (), "", "source frame (real data), -1 for synthetic", -1),
    Field("align_median_m", "float32", (), "m", "median |rendered - real depth| over the union of the rendered object and its label, a render miss counting as the real depth (real data), NaN for synthetic"),
    Field("align_p90_m", "float32", (), "m", "90th percentile of the same, NaN for synthetic"),
    Field("params", "json", (), "", "per-sample parameters as JSON: lights, materials, background, ..."),
)

#: Fields a shard holds when its pipeline produces them (the synthetic pipeline with clutter, with
#: ``render.layers`` > 1); a shard without them is complete. Written for every sample of a shard or for none.
OPTIONAL_FIELDS: tuple[Field, ...] = (
    Field("amodal_mask", "uint8", ("H", "W"), "bool", "silhouette of the whole object as if no other object were there (1), cropped by the rule of 'mask'; mask <= amodal_mask everywhere", 0, 1, image=True),
    Field("occluded_fraction", "float32", (), "1", "1 - visible / amodal pixels of the object in the full frame, before cropping", 0.0, 1.0),
    Field("layers", "float32", ("L", 2, "H", "W"), "m", "the first L solid intervals (z_entry, z_exit) along each pixel ray across all objects, planar z, zeros after the last; resampled per region like 'depth' (object pixels from object pixels, each layer from pixels that have it), so no interval mixes with zeros; layer 0 is depth and depth + thickness on the mask", 0.0, 100.0, image=True),
)
ALL_FIELDS = FIELDS + OPTIONAL_FIELDS
FIELD_BY_NAME = {f.name: f for f in ALL_FIELDS}

FILE_ATTRS = {
    "spec_version": "int, SPEC_VERSION",
    "source": "'synthetic' or 'real'",
    "config_hash": "sha256 of the canonical JSON of the config",
    "tool_version": "xsection version",
    "blender_version": "bpy.app.version_string of the renderer",
    "shard_index": "int",
    "num_items": "int, items (samples or frames) the shard was rendered from; a rerun keeps a shard only if it matches",
    "crop_width": "int",
    "crop_height": "int",
    "object_names": "JSON list of object names; object_id indexes it",
    "content_sha256": "sha256 of the per-field digests in FIELDS order, computed by write_shard from the arrays it "
                      "wrote; a rerun re-renders a shard whose stored data no longer matches it",
    "field_sha256": "JSON object: field name -> sha256 of that field's data (names the field that changed)",
}

#: Attributes a shard may carry (older shards and analytic toy shards have none).
OPTIONAL_FILE_ATTRS = {
    "render_device": 'JSON {"type": "CPU" | "CUDA" | "OPTIX", "name": ...} of the Cycles device that rendered the shard',
    "items": "the items (sample indices, frames) the shard was rendered from (items_attr); a rerun keeps a shard only "
             "if they are the items its name stands for (shards without it: by their 'sample_index' field)",
}

#: Items encoded in full up to this many characters; beyond, the ``items`` attribute keeps their sha256 (HDF5
#: keeps attributes in the object header, which holds 64 KiB).
MAX_ITEMS_CHARS = 16_384


class SpecError(ValueError):
    """A shard, manifest or sample that does not follow the spec; the message names file and field."""


def field_shape(field: Field, crop_width: int, crop_height: int, layers: int | None = None) -> tuple[int, ...]:
    """Concrete array shape of ``field`` for one sample, with ``H``/``W`` replaced by the crop size in pixels and
    ``L`` by ``layers`` (needed for a field that has it)."""
    if "L" in field.shape and layers is None:
        raise ValueError(f"field '{field.name}' has a layer axis: give its number of layers")
    return tuple(crop_height if s == "H" else crop_width if s == "W" else layers if s == "L" else s for s in field.shape)


def present_fields(names) -> tuple[Field, ...]:
    """The fields a shard holds: all of :data:`FIELDS`, then the :data:`OPTIONAL_FIELDS` among ``names``."""
    names = set(names)
    return FIELDS + tuple(f for f in OPTIONAL_FIELDS if f.name in names)


def shard_name(index: int) -> str:
    """File name of shard ``index`` inside the shard folder."""
    return f"shard-{index:05d}.h5"


_SHARD_NAME = re.compile(r"shard-(\d{5,})\.h5")


def shard_index_of(name: str) -> int | None:
    """The index a shard's file name stands for (``shard-00007.h5`` -> 7), None for any other name."""
    m = _SHARD_NAME.fullmatch(name)
    return int(m.group(1)) if m else None


def is_plain_file_name(name: Any) -> bool:
    """True for a bare file name: no folder, no ``..``, not absolute, so it stays inside the shard folder."""
    return (isinstance(name, str) and name not in ("", ".", "..") and "/" not in name and "\\" not in name
            and "\0" not in name and not Path(name).is_absolute())


def items_attr(items: Iterable[Any]) -> str:
    """The ``items`` attribute of a shard rendered from ``items``: canonical JSON, equal for equal items.

    A run of consecutive integers (synthetic sample indices) is ``{"range": [start, stop]}``; other items are
    listed (tuples as lists); a list too long for an attribute is ``{"sha256": ...}`` of its JSON.
    """
    items = [list(i) if isinstance(i, tuple) else i for i in items]
    ints = [int(i) for i in items if isinstance(i, (int, np.integer)) and not isinstance(i, bool)]
    if items and len(ints) == len(items) and ints == list(range(ints[0], ints[0] + len(ints))):
        return json.dumps({"range": [ints[0], ints[0] + len(ints)]})
    text = json.dumps(items, sort_keys=True, default=int)
    if len(text) > MAX_ITEMS_CHARS:
        return json.dumps({"sha256": hashlib.sha256(text.encode()).hexdigest()})
    return text


def item_ints(attr: str) -> list[int] | None:
    """The integer items an ``items`` attribute lists, None where they are not integers or only a digest."""
    try:
        value = json.loads(attr)
    except (TypeError, ValueError):
        return None
    if isinstance(value, dict) and isinstance(value.get("range"), list) and len(value["range"]) == 2:
        return list(range(int(value["range"][0]), int(value["range"][1])))
    if isinstance(value, list) and all(isinstance(i, int) and not isinstance(i, bool) for i in value):
        return value
    return None


def _short(values: list, limit: int = 8) -> str:
    return str(values) if len(values) <= limit else f"[{', '.join(map(str, values[:limit]))}, ... ({len(values)})]"


def identity_problems(h5, index: int | None, items: Sequence[Any] | None = None) -> list[str]:
    """What contradicts the name of an open shard: ``index`` is the index its file name stands for, ``items``
    those that index stands for in the plan (None: not known, as for the validator).

    A shard says which it is three ways: its ``shard_index`` attribute, its ``items`` attribute (written by
    engines since the attribute existed) and, for integer items, the ``sample_index`` of its samples, which
    is how a shard written before ``items`` existed is checked. Each message names the attribute or field.
    """
    problems = []
    stored_index = h5.attrs.get("shard_index")
    if index is not None and stored_index is not None and int(stored_index) != index:
        problems.append(f"attribute 'shard_index' is {int(stored_index)}, its file name says {index}")
    stored_items = h5.attrs.get("items")
    if isinstance(stored_items, bytes):
        stored_items = stored_items.decode()
    if items is not None and stored_items is not None and stored_items != items_attr(items):
        problems.append(f"attribute 'items' is {stored_items}, shard {index} holds {items_attr(items)}")
    if problems or "sample_index" not in h5:
        return problems
    held = sorted(int(i) for i in h5["sample_index"][()])
    if items is not None:
        expected = item_ints(items_attr(items))
        # A shard without samples (a marker of work done elsewhere) has no sample_index to say which it is.
        if stored_items is None and expected is not None and held and held != sorted(expected):
            problems.append(f"field 'sample_index' holds samples {_short(held)}, shard {index} holds "
                            f"{_short(sorted(expected))}")
    elif stored_items is not None:
        listed = item_ints(stored_items)
        stray = sorted(set(held) - set(listed)) if listed is not None else []
        if stray:
            problems.append(f"field 'sample_index' holds samples {_short(stray)} not among its attribute 'items' "
                            f"{stored_items}")
    return problems


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes, read in ``chunk``-byte blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def config_hash(config: Mapping[str, Any]) -> str:
    """Hex SHA-256 of ``config`` as canonical JSON (sorted keys): equal configs hash equal."""
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()


def check_sample(sample: Mapping[str, Any], crop_width: int, crop_height: int, where: str = "sample") -> None:
    """Raise :class:`SpecError` if ``sample`` lacks a field or has a wrong shape, dtype kind or range.

    Optional fields are checked where present; ``layers`` needs at least 2 layers (one layer is ``depth`` and
    ``thickness``, which every shard has).
    """
    for f in present_fields(sample):
        if f.name not in sample:
            raise SpecError(f"{where}: missing field '{f.name}'")
        if f.dtype == "json":
            continue
        value = np.asarray(sample[f.name])
        layers = None
        if "L" in f.shape:
            layers = value.shape[0] if value.ndim == len(f.shape) else -1
            if layers < 2:
                raise SpecError(f"{where}: field '{f.name}' has shape {value.shape}, spec says (L >= 2, 2, H, W)")
        want = field_shape(f, crop_width, crop_height, layers)
        if value.shape != want:
            raise SpecError(f"{where}: field '{f.name}' has shape {value.shape}, spec says {want}")
        if value.dtype.kind == "f" and f.name not in ("align_median_m", "align_p90_m") and not np.all(np.isfinite(value)):
            raise SpecError(f"{where}: field '{f.name}' contains NaN or infinity")


def field_digest(field: Field, data: np.ndarray) -> str:
    """sha256 of one field's data for all samples, as written (numbers) or as stored (JSON strings).

    Numbers hash their shape and their bytes in the spec dtype; JSON fields hash each UTF-8 string followed by
    a NUL byte, so the digest is the same for the ``str`` objects written and the ``bytes`` h5py reads back.
    """
    h = hashlib.sha256(field.name.encode() + b"\0")
    if field.dtype == "json":
        for s in data:
            h.update((s.encode() if isinstance(s, str) else bytes(s)) + b"\0")
    else:
        arr = np.ascontiguousarray(data, dtype=field.dtype)
        h.update(repr(arr.shape).encode())
        h.update(arr.tobytes())
    return h.hexdigest()


def content_digest(field_digests: Mapping[str, str]) -> str:
    """The shard's ``content_sha256``: sha256 over the per-field digests in :data:`ALL_FIELDS` order (of the
    fields the shard holds, so a shard without optional fields has the digest it had before they existed)."""
    return hashlib.sha256("".join(field_digests[f.name] for f in present_fields(field_digests)).encode()).hexdigest()


def content_mismatches(h5) -> list[str]:
    """Fields of an open shard whose stored data differ from the digests written with it.

    ``["content_sha256"]`` if the shard carries no content checksum (written by an older writer) or the
    per-field digests themselves were altered; ``[]`` for an intact shard. Unreadable data raises ``OSError``.
    """
    stored, per_field = h5.attrs.get("content_sha256"), h5.attrs.get("field_sha256")
    if stored is None or per_field is None:
        return ["content_sha256"]
    per_field = json.loads(per_field)
    fields = present_fields(per_field)
    if set(per_field) != {f.name for f in fields} or content_digest(per_field) != stored:
        return ["content_sha256"]
    # An optional dataset the digests do not list was added afterwards: a change like any other.
    extra = [f.name for f in OPTIONAL_FIELDS if f.name in h5 and f.name not in per_field]
    return [f.name for f in fields if f.name not in h5 or field_digest(f, h5[f.name][()]) != per_field[f.name]] + extra


def describe_dataset(ds, field: Field) -> None:
    """Units travel with the data: the spec's ``units`` ("1" = dimensionless, as in CF/UDUNITS) and a one-line
    ``description`` on an HDF5 dataset."""
    ds.attrs["units"] = field.unit or "1"
    ds.attrs["description"] = field.doc


def write_shard(path: Path, samples: list[Mapping[str, Any]], attrs: Mapping[str, Any],
                crop_width: int, crop_height: int) -> str:
    """Write ``samples`` to ``path`` atomically (temporary name, fsync, rename); return its sha256.

    The content checksum (``content_sha256``, ``field_sha256``) is computed from the arrays handed to HDF5,
    not read back from the file, so it certifies the data this call wrote.
    """
    import h5py

    path = Path(path)
    for i, s in enumerate(samples):
        check_sample(s, crop_width, crop_height, where=f"{path.name}: sample {i}")
    fields = present_fields(samples[0]) if samples else FIELDS
    for i, s in enumerate(samples):
        if present_fields(s) != fields:
            theirs = {f.name for f in present_fields(s)} ^ {f.name for f in fields}
            raise SpecError(f"{path.name}: sample {i}: optional field(s) {sorted(theirs)} present in some samples of "
                            f"the shard only (all or none)")
        if "layers" in s and np.shape(s["layers"])[0] != np.shape(samples[0]["layers"])[0]:
            raise SpecError(f"{path.name}: sample {i}: field 'layers' has {np.shape(s['layers'])[0]} layers, "
                            f"sample 0 has {np.shape(samples[0]['layers'])[0]}")
    path.parent.mkdir(parents=True, exist_ok=True)
    n = len(samples)
    digests: dict[str, str] = {}
    with atomic_write(path) as tmp:
        with h5py.File(tmp, "w") as h5:
            for key, value in attrs.items():
                h5.attrs[key] = value
            h5.attrs["spec_version"] = SPEC_VERSION
            h5.attrs["crop_width"] = crop_width
            h5.attrs["crop_height"] = crop_height
            h5.attrs["num_samples"] = n
            for f in fields:
                if f.dtype == "json":
                    data = [json.dumps(s[f.name], sort_keys=True) for s in samples]
                    digests[f.name] = field_digest(f, data)
                    describe_dataset(h5.create_dataset(f.name, data=np.array(data, dtype=object), dtype=h5py.string_dtype()), f)
                    continue
                shape = field_shape(f, crop_width, crop_height, np.shape(samples[0][f.name])[0] if n and "L" in f.shape else 0)
                data = np.stack([np.asarray(s[f.name], dtype=f.dtype) for s in samples]) if n else np.zeros((0, *shape), f.dtype)
                kwargs = {"chunks": (1, *shape), "compression": "lzf"} if f.image and n else {}
                digests[f.name] = field_digest(f, data)
                describe_dataset(h5.create_dataset(f.name, data=data, **kwargs), f)
            h5.attrs["field_sha256"] = json.dumps(digests, sort_keys=True)
            h5.attrs["content_sha256"] = content_digest(digests)
        digest = sha256_file(tmp)
    return digest


def shard_is_current(path: Path, config_hash: str, count_attr: str, expected: int, verify: bool = False,
                     index: int | None = None, items: Sequence[Any] | None = None) -> bool:
    """True for a complete shard (final name) of this config: same ``config_hash`` and ``count_attr == expected``,
    with ``index`` / ``items`` the shard its name stands for (:func:`identity_problems`), and with ``verify`` its
    data still match the content checksum written with it (every byte is read).

    Anything else (missing, unreadable, another config, another size, another shard, changed data) is to be
    rendered again; :func:`stale_reason` says which.
    """
    return stale_reason(path, config_hash, count_attr, expected, verify, index, items) is None


#: :func:`stale_reason` of a shard that does not exist yet (nothing to report).
MISSING = "missing"


def stale_reason(path: Path, config_hash: str, count_attr: str, expected: int, verify: bool = False,
                 index: int | None = None, items: Sequence[Any] | None = None) -> str | None:
    """Why the shard at ``path`` is not current (see :func:`shard_is_current`), None when it is;
    :data:`MISSING` when there is no file."""
    import h5py

    path = Path(path)
    if not path.exists():
        return MISSING
    try:
        with h5py.File(path, "r") as h5:
            stored = h5.attrs.get("config_hash")
            if stored != config_hash:
                return f"attribute 'config_hash' {str(stored)[:12]}... is of another config than {config_hash[:12]}..."
            count = int(h5.attrs.get(count_attr, -1))
            if count != expected:
                return f"attribute '{count_attr}' is {count}, this run plans {expected} items for it"
            identity = identity_problems(h5, index, items)
            if identity:
                return "; ".join(identity)
            bad = content_mismatches(h5) if verify else []
            return f"data differ from the content checksum written with them (fields {bad})" if bad else None
    except (OSError, KeyError, ValueError) as exc:  # unreadable, truncated or damaged beyond HDF5's own checks
        return f"unreadable ({exc})"


def manifest_entry(path: Path) -> dict:
    """The manifest's record of one complete shard: file name, sample count, sha256, split counts, render device.

    The file's sha256 is adopted only after its data are verified against the content checksum written with
    them; a shard that fails raises :class:`SpecError` naming the file and the fields.
    """
    import h5py

    path = Path(path)
    with h5py.File(path, "r") as h5:
        bad = content_mismatches(h5)
        if bad:
            raise SpecError(f"{path}: data differ from the content checksum written with them (fields {bad})")
        splits = h5["split"][()]
        n = int(h5.attrs["num_samples"])
        device = h5.attrs.get("render_device")
    entry = {"file": path.name, "num_samples": n, "sha256": sha256_file(path), "splits": split_counts(splits)}
    if device is not None:  # shards written before the attribute existed have none
        entry["render_device"] = json.loads(device)
    return entry


def split_counts(splits: np.ndarray) -> dict:
    """{split name: count} of a shard's ``split`` codes; ``test_objects`` only where present, so manifests of
    datasets without held-out objects read as before."""
    counts = {name: int((splits == code).sum()) for code, name in enumerate(SPLITS)}
    if not counts["test_objects"]:
        del counts["test_objects"]
    return counts


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write ``obj`` as indented, key-sorted JSON to ``path`` through a temporary name and a rename."""
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=True))


def read_manifest(root: Path) -> dict:
    """Load and check ``root/manifest.json``; errors name the file and the field."""
    path = Path(root) / MANIFEST
    if not path.exists():
        raise SpecError(f"{path}: no manifest (is this a dataset folder, and did its run finish?)")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise SpecError(f"{path}: invalid JSON ({exc})") from exc
    for key in ("spec_version", "shards", "object_names", "crop_width", "crop_height"):
        if key not in manifest:
            raise SpecError(f"{path}: missing field '{key}'")
    if manifest["spec_version"] != SPEC_VERSION:
        raise SpecError(f"{path}: spec_version {manifest['spec_version']}, this reader understands {SPEC_VERSION}")
    for i, entry in enumerate(manifest["shards"]):
        for key in ("file", "num_samples", "sha256", "splits"):
            if key not in entry:
                raise SpecError(f"{path}: shards[{i}] missing field '{key}'")
        check_entry_file(path, i, entry["file"])
    return manifest


def check_entry_file(manifest_path: Path, i: int, name: Any) -> None:
    """Raise :class:`SpecError` naming entry ``shards[i]`` of ``manifest_path`` if its ``file`` is not a bare file
    name: every reader joins it to the shard folder, and an absolute path or ``..`` would lead outside."""
    if not is_plain_file_name(name):
        raise SpecError(f"{manifest_path}: shards[{i}]: file {name!r} is not a shard file name inside "
                        f"{Path(manifest_path).parent / SHARD_DIR}")


def shard_paths(root: Path, manifest: dict | None = None) -> list[Path]:
    """Paths of the shards the manifest of ``root`` lists (read from disk unless ``manifest`` is given)."""
    manifest = manifest or read_manifest(root)
    return [Path(root) / SHARD_DIR / e["file"] for e in manifest["shards"]]


def sample_locations(root: Path, split: str | None = None) -> list[tuple[Path, int]]:
    """(shard path, row) for every sample of ``split`` (None = all), in manifest order.

    Reads only the small ``split`` dataset of each shard, so it is cheap for large datasets.
    """
    import h5py

    if split is not None and split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS} or None, got {split!r}")
    out: list[tuple[Path, int]] = []
    for path in shard_paths(root):
        with h5py.File(path, "r") as h5:
            splits = h5["split"][()]
        rows = range(len(splits)) if split is None else np.flatnonzero(splits == SPLITS.index(split))
        out.extend((path, int(r)) for r in rows)
    return out


def read_sample(h5, row: int, fields: Iterable[str] | None = None) -> dict:
    """One sample as a dict of numpy arrays (``params`` decoded from JSON) from an open h5py file.

    ``fields`` None reads every field the shard holds (the optional ones it has included).
    """
    out = {}
    for name in fields or [f.name for f in ALL_FIELDS if f.name in h5]:
        value = h5[name][row]
        if FIELD_BY_NAME[name].dtype == "json":
            out[name] = json.loads(value.decode() if isinstance(value, bytes) else value)
        else:
            out[name] = np.asarray(value)
    return out


def _markdown_row(f: Field) -> str:
    shape = "(" + ", ".join(str(s) for s in f.shape) + ("," if len(f.shape) == 1 else "") + ")"
    rng = "" if f.low is None and f.high is None else f"[{'' if f.low is None else f.low}, {'' if f.high is None else f.high}]"
    dtype = "UTF-8 string (JSON)" if f.dtype == "json" else f.dtype
    return f"| `{f.name}` | {dtype} | {shape} | {f.unit} | {rng} | {f.doc} |"


def markdown() -> str:
    """``SPEC.md``: the human-readable form of this module's tables."""
    lines = [f"# Shard spec, version {SPEC_VERSION}", "",
             "Machine-readable source: `shards.py` in this folder (`FIELDS`, `FILE_ATTRS`); the writer (`write_shard`), the",
             "validator (`xsection validate`) and every reader (the trainer's `ShardDataset`, `xsection preview`) use it.",
             "This page is generated from it (`python -m xsection_toolkit.dataset_spec.shards --markdown`).", "",
             "## Folder", "", "```",
             "DIR/manifest.json            written last; lists complete shards with sha256, sample and split counts",
             "DIR/shards/shard-00000.h5    N samples; written as shard-00000.h5.tmp-<pid>, renamed when complete",
             "DIR/previews/                contact_sheet.png, thickness_histogram.png, stats.json (xsection preview)", "```", "",
             "Manifest fields: `spec_version`, `source` (`synthetic` | `real`), `config`, `config_hash`, `object_names`",
             "(`object_id` indexes it), `crop_width`, `crop_height`, `planned_shards`, `complete`, `num_samples`,",
             "`shards[]` = `{file, num_samples, sha256, splits: {train, val[, test_objects]}, render_device}`, `render_devices` (the",
             "distinct `render_device` of the shards), `warnings` (mesh repairs and renderer warnings of the run, also",
             "kept per shard in its `warnings` attribute).", "",
             "## Datasets (leading axis N = samples in the shard)", "",
             "Images are chunked one sample per chunk and LZF-compressed. `H`, `W` are the crop size "
             f"(default {CROP_SIZE[1]}, {CROP_SIZE[0]}).", "",
             "| name | dtype | per-sample shape | unit | range | meaning |", "|---|---|---|---|---|---|"]
    lines += [_markdown_row(f) for f in FIELDS]
    lines += ["", "Optional datasets (a shard holds each for all of its samples or for none; `L` = layers, >= 2):", "",
              "| name | dtype | per-sample shape | unit | range | meaning |", "|---|---|---|---|---|---|"]
    lines += [_markdown_row(f) for f in OPTIONAL_FIELDS]
    lines += ["", "## File attributes", "", "| name | meaning |", "|---|---|"]
    lines += [f"| `{k}` | {v} |" for k, v in FILE_ATTRS.items()]
    lines += [f"| `{k}` (optional) | {v} |" for k, v in OPTIONAL_FILE_ATTRS.items()]
    lines += ["| `num_samples`, `crop_width`, `crop_height` | written by `write_shard` |", "",
              "## Conventions", "",
              "- `crop_box` is in full-frame pixel-corner coordinates; crop pixel centre `(a, b)` maps to full-frame centre",
              "  `u = x0 + (a + 0.5) (x1 - x0) / W - 0.5` (`dataset_spec/crop.py`). Boxes may leave the frame (zero padding).",
              "- The crop rule (`crop.crop_object`, used by every pipeline and by the predictor's paste-back): `mask` is",
              "  bilinear coverage >= 0.5; `thickness` is a bilinear resample over object pixels only (normalised by their",
              "  weight) and exactly 0 where `mask` is 0; `depth` is resampled per region, object pixels from object pixels",
              "  and background from background, over valid pixels only (a pixel whose taps in its region are mostly holes",
              "  stays 0), so no pixel takes a depth between the object's and the background's; `rgb` is plain bilinear,",
              "  except that a synthetic crop whose box is larger than the crop is rendered on the crop's own pixels",
              "  (`render.rgb_grid: crop`, the default; `params.rgb_grid` is then `\"crop\"`) and composited over the",
              "  background's bilinear crop. `xsection validate` checks thickness against the mask per sample.",
              "- `amodal_mask` follows the rule of `mask` (coverage >= 0.5 of the unoccluded silhouette); with clutter the crop",
              "  box is the amodal silhouette's, so the occluded part of the object lies inside the crop. `layers` are resampled",
              "  per region like `depth` (inside `mask` from the object's pixels, outside from the others), each layer over the",
              "  pixels that have it; a pixel whose resampled intervals would cross takes its nearest full-frame stack.",
              "  The validator checks `mask <= amodal_mask`, `occluded_fraction` against the crop's masks, and per interval",
              "  `entry <= exit`, order, zeros after the last and layer 0 against `depth` and `thickness` on the mask.",
              "- Synthetic samples with clutter list their distractors in `params[\"distractors\"]`: `object` (name), `object_id`",
              "  (in the clutter source), `world_from_object` (4x4), `material`, `instance` (id in the render); also",
              "  `support_plane_z` (m or null), `occlusion_estimate` (projected, before the render) and `clutter_attempt`",
              "  (the placement search that was kept; `ClutterPlanner.place(plan, clutter_attempt)` re-makes it).",
              "- Synthetic depth is composited: the background is shifted back so the object sits in front of it.",
              "- Real (YCB-Video) crops keep the sensor's holes (0) for test-time inpainting; `align_*` give the agreement",
              "  of the rendered model depth with the real depth for that object.", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    import sys

    if sys.argv[1:] == ["--markdown"]:
        sys.stdout.write(markdown())
    else:
        sys.exit("usage: python -m xsection_toolkit.dataset_spec.shards --markdown > dataset_spec/SPEC.md")
