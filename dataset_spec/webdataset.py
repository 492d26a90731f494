"""The WebDataset layout of a dataset: member names, ``info.json``, and a random-access reader of the tars.

``xsection export DATASET --to webdataset --out DIR`` writes (and a run with ``output.format: webdataset``
writes the same in ``OUT/webdataset/``, ``pipelines/export.py``'s ``finish_run``)::

    DIR/
      shard-000000.tar     # at most MAX_SAMPLES_PER_TAR samples each, in the dataset's manifest order
      shard-000001.tar     # (each written to a temporary name and renamed when complete)
      key_to_shard.json    # {key: tar file name}
      info.json            # written last; lists complete tars only (without it the folder is no dataset)

Each sample is one key (:func:`sample_key`, ``<shard>_<row>`` of the HDF5 shard it came from) and, contiguous in
its tar, one member per numeric field of the shard spec (:func:`member_suffix`: ``<key>.depth.npy``, ...; the
``numpy.save`` format in the spec's dtype and per-sample shape, 0-d for scalars) and ``<key>.json`` (split and
object names, the scalar fields as plain JSON numbers with NaN as null, ``params``, the HDF5 origin and the unit
of every field). WebDataset lowercases suffixes, so the member names are lowercase (``K`` is ``k.npy``).

The ``webdataset`` package reads the tars with no toolkit code (``wds.WebDataset(urls).decode()``); this module's
:class:`TarIndex` and :class:`TarShard` read them by sample, with the standard library, for the trainer's
map-style dataset: the member offsets come from the tar headers, so a sample costs one seek and one read per field.
"""

from __future__ import annotations

import io
import json
import math
import tarfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from xsection_toolkit.dataset_spec import shards as spec

#: Version of this layout (``info.json``'s ``format_version``), apart from the shard spec's version.
FORMAT = "xsection-webdataset"
FORMAT_VERSION = 1
INFO = "info.json"
KEY_TO_SHARD = "key_to_shard.json"
#: Tars stay small enough to shuffle and stream (WebDataset's advice is 100 MB - 1 GB; 1,000 crops of the default
#: size are about 150 MB uncompressed).
MAX_SAMPLES_PER_TAR = 1000
JSON_SUFFIX = "json"


def tar_name(index: int) -> str:
    """File name of tar ``index``: ``shard-000000.tar``."""
    return f"shard-{index:06d}.tar"


def sample_key(shard: int, row: int) -> str:
    """The key of row ``row`` of the ``shard``-th shard the manifest lists: ``00000_000003``.

    Unique in a dataset and stable across exports; free of dots, which WebDataset reads as the start of a suffix.
    """
    return f"{shard:05d}_{row:06d}"


def member_suffix(name: str) -> str:
    """The member suffix of spec field ``name``: ``depth.npy``; lowercase, as WebDataset hands suffixes out."""
    return f"{name.lower()}.npy"


def array_fields(names: Iterable[str]) -> tuple[spec.Field, ...]:
    """The numeric (non-JSON) fields among a shard's ``names``, in spec order: the ``.npy`` members of a sample."""
    return tuple(f for f in spec.present_fields(names) if f.dtype != "json")


# No two spec fields may share a lowercase suffix (one member would hide the other).
assert len({member_suffix(f.name) for f in spec.ALL_FIELDS}) == len(spec.ALL_FIELDS)


def encode_npy(value: Any, dtype: str) -> bytes:
    """``numpy.save`` bytes of ``value`` as ``dtype``, without pickles (what ``numpy.load`` reads by default)."""
    # Not np.ascontiguousarray: it turns a 0-d scalar into shape (1,).
    arr = np.array(value, dtype=dtype, order="C", copy=False)
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def _plain(value: Any) -> Any:
    """``value`` as strict JSON: NaN and infinities (``align_*`` of synthetic samples) become null."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def sample_metadata(sample: Mapping[str, Any], key: str, object_names: list[str], source_file: str,
                    row: int) -> dict:
    """``<key>.json`` of one sample (a dict of the shard spec's fields, as :func:`shards.read_sample` gives).

    Returns
    -------
    dict
        ``key``; ``split`` (name) and ``object_name``; every scalar field of the spec (JSON numbers, NaN as null;
        the ``.npy`` members keep their dtypes); ``params``; ``source`` = ``{"file", "row"}`` of the HDF5 shard;
        ``units`` = {field: unit, "1" for dimensionless} of every field the sample has.
    """
    fields = spec.present_fields(sample)
    meta = {f.name: np.asarray(sample[f.name]).item() for f in fields if f.dtype != "json" and f.shape == ()}
    object_id = int(meta["object_id"])
    meta.update(key=key, split=spec.SPLITS[int(meta["split"])], params=sample["params"],
                object_name=object_names[object_id] if 0 <= object_id < len(object_names) else None,
                source={"file": source_file, "row": int(row)},
                units={f.name: f.unit or "1" for f in fields if f.dtype != "json"})
    return _plain(meta)


def field_table(fields: Iterable[spec.Field]) -> dict:
    """``info.json``'s ``fields``: {name: {member, dtype, shape (spec symbols H, W, L), unit, doc}}."""
    return {f.name: {"member": member_suffix(f.name), "dtype": f.dtype, "shape": list(f.shape), "unit": f.unit or "1",
                     "doc": f.doc} for f in fields}


def add_sample(tar: tarfile.TarFile, key: str, members: Mapping[str, bytes]) -> None:
    """Append one sample's members (suffix -> bytes) to an open tar, contiguously, as WebDataset groups them.

    Members carry fixed owners, modes and times, so the same samples give the same tar bytes (and sha256).
    """
    for suffix, data in members.items():
        info = tarfile.TarInfo(f"{key}.{suffix}")
        info.size, info.mode, info.mtime = len(data), 0o644, 0
        tar.addfile(info, io.BytesIO(data))


# -- reading ----------------------------------------------------------------------------------------------------
def is_webdataset(root: Path) -> bool:
    """True for a folder this layout describes: no HDF5 ``manifest.json`` (which always wins, so HDF5 folders read
    as they always did) and ``info.json``, or tars (an export that did not finish, which :func:`read_info` names)."""
    root = Path(root)
    if (root / spec.MANIFEST).exists():
        return False
    if (root / INFO).exists():
        return True
    return root.is_dir() and not (root / spec.MANIFEST).exists() and any(root.glob("shard-*.tar"))


def read_info(root: Path) -> dict:
    """Load and check ``root/info.json``; errors (:class:`shards.SpecError`) name the file and the field."""
    path = Path(root) / INFO
    if not path.exists():
        raise spec.SpecError(f"{path}: missing; {root} holds tars but its export did not finish (export it again)")
    try:
        info = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise spec.SpecError(f"{path}: invalid JSON ({exc})") from exc
    for key in ("format", "format_version", "spec_version", "crop_width", "crop_height", "object_names", "tars",
                "fields"):
        if key not in info:
            raise spec.SpecError(f"{path}: missing field '{key}'")
    if info["format"] != FORMAT or info["format_version"] != FORMAT_VERSION:
        raise spec.SpecError(f"{path}: format {info['format']!r} version {info['format_version']}, this reader "
                             f"understands {FORMAT!r} version {FORMAT_VERSION}")
    if info["spec_version"] != spec.SPEC_VERSION:
        raise spec.SpecError(f"{path}: spec_version {info['spec_version']}, this reader understands {spec.SPEC_VERSION}")
    for i, entry in enumerate(info["tars"]):
        for key in ("file", "num_samples", "size", "sha256", "fields"):
            if key not in entry:
                raise spec.SpecError(f"{path}: tars[{i}] missing field '{key}'")
    return info


@dataclass
class TarIndex:
    """Where each sample's members lie in one tar, read from its headers (no member data but ``split``).

    Attributes
    ----------
    path : Path
    keys : list of str, (N,)
    fields : tuple of str
        The spec fields every sample of the tar has as ``.npy`` members.
    offsets, sizes : dict of str to (N,) int64
        Byte offset of each member's data in the file and its length, per field.
    split : (N,) uint8
        The samples' ``split`` codes (:data:`shards.SPLIT_CODE`).
    """

    path: Path
    keys: list[str]
    fields: tuple[str, ...]
    offsets: dict[str, np.ndarray]
    sizes: dict[str, np.ndarray]
    split: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint8))

    def __len__(self) -> int:
        return len(self.keys)


def index_tar(path: Path, entry: Mapping[str, Any]) -> TarIndex:
    """Index one tar of an export against its ``info.json`` record ``entry`` (``num_samples``, ``size``, ``fields``).

    Raises :class:`shards.SpecError` naming the file for a tar that is truncated, changed (size or sample count
    not as recorded), unreadable, or lacks a member a sample needs.
    """
    path = Path(path)
    if not path.exists():
        raise spec.SpecError(f"{path}: listed in {INFO} but missing")
    size = path.stat().st_size
    if size != entry["size"]:
        raise spec.SpecError(f"{path}: {size} bytes, {INFO} records {entry['size']} (truncated or changed; export "
                             f"the dataset again)")
    fields = tuple(entry["fields"])
    by_suffix = {member_suffix(name): name for name in fields}
    keys: list[str] = []
    found: list[dict[str, tuple[int, int]]] = []
    try:
        with tarfile.open(path, "r:") as tar:
            for m in tar:
                key, _, suffix = m.name.partition(".")
                if not keys or keys[-1] != key:
                    keys.append(key)
                    found.append({})
                if m.offset_data + m.size > size:
                    raise spec.SpecError(f"{path}: member {m.name} ends at byte {m.offset_data + m.size}, the file "
                                         f"has {size} (truncated)")
                if suffix in by_suffix:
                    found[-1][by_suffix[suffix]] = (m.offset_data, m.size)
    except (tarfile.TarError, OSError, EOFError) as exc:
        raise spec.SpecError(f"{path}: not a readable tar ({exc})") from exc
    if len(keys) != entry["num_samples"]:
        raise spec.SpecError(f"{path}: {len(keys)} samples, {INFO} records {entry['num_samples']} (truncated or "
                             f"changed; export the dataset again)")
    for key, members in zip(keys, found):
        missing = [member_suffix(n) for n in fields if n not in members]
        if missing:
            raise spec.SpecError(f"{path}: sample {key} lacks member(s) {missing}")
    index = TarIndex(path, keys, fields,
                     {n: np.array([m[n][0] for m in found], dtype=np.int64) for n in fields},
                     {n: np.array([m[n][1] for m in found], dtype=np.int64) for n in fields})
    with open(path, "rb") as fh:
        index.split = np.array([read_member(fh, index, "split", r) for r in range(len(keys))], dtype=np.uint8)
    return index


def index_dataset(root: Path, info: dict | None = None) -> list[TarIndex]:
    """:func:`index_tar` of every tar ``info.json`` lists, in order (``info`` read from disk unless given)."""
    info = info or read_info(root)
    return [index_tar(Path(root) / e["file"], e) for e in info["tars"]]


def read_member(fh, index: TarIndex, name: str, row: int) -> np.ndarray:
    """Field ``name`` of sample ``row`` of ``index``'s tar, from its open binary file ``fh``: the stored array
    (spec dtype and per-sample shape)."""
    offset, size = int(index.offsets[name][row]), int(index.sizes[name][row])
    fh.seek(offset)
    data = fh.read(size)
    where = f"{index.path}: member {index.keys[row]}.{member_suffix(name)}"
    if len(data) != size:
        raise spec.SpecError(f"{where}: {len(data)} of {size} bytes (truncated)")
    try:
        return np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise spec.SpecError(f"{where}: not a readable .npy ({exc})") from exc


class TarShard:
    """An open tar that reads like an open HDF5 shard: ``shard["depth"][row]``, ``[r0:r1]`` (stacked) and
    ``[()]`` (all samples), the arrays as stored; ``name in shard``; ``shard.file`` is the open file."""

    def __init__(self, index: TarIndex):
        self.index = index
        self.file = open(index.path, "rb")

    def __contains__(self, name: str) -> bool:
        return name in self.index.fields

    def __getitem__(self, name: str) -> "_TarField":
        if name not in self.index.fields:
            raise KeyError(f"{self.index.path}: no field '{name}'")
        return _TarField(self, name)


class _TarField:
    def __init__(self, shard: TarShard, name: str):
        self.shard, self.name = shard, name

    def __getitem__(self, rows):
        n = len(self.shard.index)
        if isinstance(rows, (int, np.integer)):
            return read_member(self.shard.file, self.shard.index, self.name, int(rows) % n if rows < 0 else int(rows))
        rows = range(n)[slice(None) if isinstance(rows, tuple) and rows == () else rows]
        return np.stack([read_member(self.shard.file, self.shard.index, self.name, r) for r in rows])
