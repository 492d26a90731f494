"""``xsection export``: a dataset in the format its users load; WebDataset tar shards (``--to webdataset``).

The dataset is validated first (checksums, shapes, ranges: a shard that fails is named and nothing is written),
then streamed sample by sample from its HDF5 shards into tars of at most
:data:`~xsection_toolkit.dataset_spec.webdataset.MAX_SAMPLES_PER_TAR` samples (layout and member names in
``dataset_spec/webdataset.py``). Each tar is written to a temporary name and renamed when complete; ``info.json``
comes last and lists the tars with their sizes and sha256, so a folder without it is an unfinished export.

A run with ``output.format: webdataset`` (:func:`finish_run`) ends the same way: the shard engine writes and
checksums its HDF5 shards as always (so the run stays resumable shard by shard, and ``--workers`` / ``--slurm``
work unchanged), and once the dataset is complete they are exported to ``OUT/webdataset/`` and the export is
recorded in the manifest (``webdataset``). A rerun whose shards are unchanged keeps an export that still matches
them (every tar's size and sha256 as ``info.json`` records them) and exports again otherwise.
"""

from __future__ import annotations

import itertools
import json
import sys
import tarfile
from pathlib import Path
from typing import Iterator

from xsection_toolkit import __version__
from xsection_toolkit.dataset_spec import files
from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.dataset_spec import webdataset as wds

FORMATS = ("webdataset",)
#: ``output.format`` of a dataset config (``config.schema.json``): what a run leaves besides its HDF5 shards.
OUTPUT_FORMATS = ("hdf5", "webdataset")
DEFAULT_OUTPUT_FORMAT = "hdf5"
#: Where a run with ``output.format: webdataset`` writes its tars, inside its output folder.
RUN_EXPORT_DIR = "webdataset"


def _samples(root: Path, manifest: dict) -> Iterator[tuple[str, dict, str, int]]:
    """(key, sample, shard file, row) of every sample in manifest order, one sample in memory at a time."""
    import h5py

    for k, path in enumerate(spec.shard_paths(root, manifest)):
        try:
            with h5py.File(path, "r") as h5:
                for row in range(int(h5.attrs["num_samples"])):
                    yield wds.sample_key(k, row), spec.read_sample(h5, row), path.name, row
        except (OSError, KeyError) as exc:
            raise spec.SpecError(f"{path}: unreadable while exporting ({exc})") from exc


def _prepare_out(out: Path, root: Path) -> None:
    """Make ``out`` ready: new or empty, or an earlier export (whose ``info.json`` goes first, so a run that fails
    halfway leaves no folder that claims a mix of old and new tars)."""
    if out.resolve() == root.resolve() or (out / spec.MANIFEST).exists():
        raise ValueError(f"--out {out}: is an HDF5 dataset folder; export into a folder of its own")
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: not a folder")
    if out.is_dir() and not (out / wds.INFO).exists():
        ours = {wds.KEY_TO_SHARD}
        other = [p.name for p in out.iterdir()
                 if not (p.name in ours or p.name.startswith("shard-") and ".tar" in p.name)]
        if other:
            raise ValueError(f"--out {out}: not empty and not an export ({', '.join(sorted(other)[:3])} ...)")
    out.mkdir(parents=True, exist_ok=True)
    (out / wds.INFO).unlink(missing_ok=True)
    for tmp in out.glob(f"*{files.TMP_MARKER}*"):
        if files.is_stale_temporary(tmp):
            tmp.unlink(missing_ok=True)


def export_webdataset(root: Path, out: Path, samples_per_tar: int = wds.MAX_SAMPLES_PER_TAR, progress: bool = True,
                      validate: bool = True) -> dict:
    """Write the dataset folder ``root`` as WebDataset tars into ``out``; returns the ``info.json`` written.

    Parameters
    ----------
    root : Path
        HDF5 dataset folder (``manifest.json``, ``shards/``).
    out : Path
        Output folder: new, empty, or an earlier export (replaced).
    samples_per_tar : int
        1 .. :data:`~xsection_toolkit.dataset_spec.webdataset.MAX_SAMPLES_PER_TAR`.
    progress : bool
        A tqdm bar over the samples, on stderr.
    validate : bool
        Refuse a dataset that ``xsection validate`` (with checksums) fails; off only for data just validated.

    Raises
    ------
    shards.SpecError
        The dataset fails validation (the message lists each problem with its shard) or a shard is unreadable.
    ValueError
        ``samples_per_tar`` out of range, or ``out`` is not a folder an export may write.
    """
    from tqdm import tqdm

    from xsection_toolkit.pipelines.validate import validate_dataset

    root, out = Path(root), Path(out)
    if not 1 <= samples_per_tar <= wds.MAX_SAMPLES_PER_TAR:
        raise ValueError(f"--samples-per-tar {samples_per_tar}: must be 1 to {wds.MAX_SAMPLES_PER_TAR}")
    manifest = spec.read_manifest(root)
    if validate:
        report = validate_dataset(root, checksums=True)
        if not report.ok:
            raise spec.SpecError(f"{root}: fails validation, not exported:\n  " + "\n  ".join(report.problems))
    _prepare_out(out, root)
    object_names = list(manifest["object_names"])
    total = sum(int(e["num_samples"]) for e in manifest["shards"])
    samples = _samples(root, manifest)
    tars, key_to_shard, present = [], {}, {}
    with tqdm(total=total, unit="sample", desc="export", disable=not progress, dynamic_ncols=True,
              file=sys.stderr) as bar:
        for t in itertools.count():
            # One sample is read ahead to know whether another tar is needed; the rest stream through.
            first = next(samples, None)
            if first is None:
                break
            chunk = itertools.chain([first], itertools.islice(samples, samples_per_tar - 1))
            tars.append(_write_tar(out / wds.tar_name(t), chunk, object_names, key_to_shard, present, bar))
    for stale in out.glob("shard-*.tar"):  # tars of an earlier, larger export
        if stale.name not in {e["file"] for e in tars}:
            stale.unlink()
    spec.write_json_atomic(out / wds.KEY_TO_SHARD, key_to_shard)
    shard_attrs = _first_shard_attrs(root, manifest)
    info = {
        "format": wds.FORMAT, "format_version": wds.FORMAT_VERSION, "spec_version": spec.SPEC_VERSION,
        "tool_version": __version__, "source": manifest.get("source", shard_attrs.get("source")),
        "config_hash": manifest.get("config_hash", shard_attrs.get("config_hash")),
        "config": manifest.get("config"), "crop_width": int(manifest["crop_width"]),
        "crop_height": int(manifest["crop_height"]), "object_names": object_names,
        "fields": wds.field_table(spec.FIELD_BY_NAME[n] for n in present),
        "units": {n: spec.FIELD_BY_NAME[n].unit or "1" for n in present},
        "samples_per_tar": samples_per_tar, "num_samples": len(key_to_shard),
        "splits": {name: sum(e["splits"].get(name, 0) for e in tars) for name in spec.SPLITS},
        "tars": tars,
        "exported_from": {"path": str(root.resolve()), "shards": [{"file": e["file"], "sha256": e["sha256"]}
                                                                  for e in manifest["shards"]]},
    }
    spec.write_json_atomic(out / wds.INFO, info)
    return info


def _write_tar(path: Path, chunk, object_names: list[str], key_to_shard: dict, present: dict, bar) -> dict:
    """One tar of ``chunk``'s samples, atomically; returns its ``info.json`` record."""
    import numpy as np

    fields: tuple[spec.Field, ...] | None = None
    splits = []
    try:
        with files.atomic_write(path) as tmp:
            with tarfile.open(tmp, "w", format=tarfile.USTAR_FORMAT) as tar:
                for key, sample, source_file, row in chunk:
                    # Optional fields are per HDF5 shard; a tar that spans two keeps those both have.
                    mine = wds.array_fields(sample)
                    fields = mine if fields is None else tuple(f for f in fields if f in mine)
                    members = {wds.member_suffix(f.name): wds.encode_npy(sample[f.name], f.dtype) for f in mine}
                    meta = wds.sample_metadata(sample, key, object_names, source_file, row)
                    members[wds.JSON_SUFFIX] = json.dumps(meta, sort_keys=True, allow_nan=False).encode()
                    wds.add_sample(tar, key, members)
                    key_to_shard[key] = path.name
                    splits.append(int(sample["split"]))
                    present.update(dict.fromkeys(f.name for f in mine))
                    bar.update(1)
            digest = spec.sha256_file(tmp)
            size = tmp.stat().st_size
    except OSError as exc:
        raise OSError(f"{path}: could not write ({exc})") from exc
    return {"file": path.name, "num_samples": len(splits), "size": size, "sha256": digest,
            "splits": spec.split_counts(np.asarray(splits)), "fields": [f.name for f in fields]}


def _first_shard_attrs(root: Path, manifest: dict) -> dict:
    """``source`` and ``config_hash`` of the first shard, for manifests that do not carry them."""
    import h5py

    paths = spec.shard_paths(root, manifest)
    if not paths:
        return {}
    with h5py.File(paths[0], "r") as h5:
        return {k: str(h5.attrs[k]) for k in ("source", "config_hash") if k in h5.attrs}


def output_format(config: dict) -> str:
    """``output.format`` of a (validated) dataset config: one of :data:`OUTPUT_FORMATS`, default ``hdf5``."""
    return (config.get("output") or {}).get("format", DEFAULT_OUTPUT_FORMAT)


def current_export(root: Path, out: Path, manifest: dict) -> dict | None:
    """The ``info.json`` of the export in ``out`` if it was made from exactly the shards ``manifest`` lists (names
    and sha256) and every tar it lists is intact (size and sha256 as recorded); None otherwise."""
    try:
        info = wds.read_info(out)
    except spec.SpecError:
        return None
    made_from = [{"file": e["file"], "sha256": e["sha256"]} for e in manifest["shards"]]
    if (info.get("exported_from") or {}).get("shards") != made_from:
        return None
    for t in info["tars"]:
        path = out / str(t["file"])
        if not path.is_file() or path.stat().st_size != t["size"] or spec.sha256_file(path) != t["sha256"]:
            return None
    return info


def finish_run(root: Path, progress: bool = True) -> dict | None:
    """The last step of a run whose config asks for ``output.format: webdataset``.

    Exports the complete dataset ``root`` (validated first) to ``root/webdataset/`` with
    :func:`export_webdataset`, unless an export of exactly its shards is already there and intact (a rerun), and
    records the export in the manifest as ``webdataset``: ``{path, format, format_version, num_samples, tars,
    info_sha256}``. Returns that record, or None for an incomplete dataset (nothing is exported until every shard
    is written; the rerun that completes it exports).

    Raises
    ------
    shards.SpecError
        The dataset fails validation (nothing is exported) or a shard is unreadable.
    """
    root = Path(root)
    manifest = spec.read_manifest(root)
    if not manifest.get("complete", False):
        return None
    out = root / RUN_EXPORT_DIR
    info = current_export(root, out, manifest)
    if info is None:
        info = export_webdataset(root, out, progress=progress, validate=True)
    record = {"path": RUN_EXPORT_DIR, "format": info["format"], "format_version": info["format_version"],
              "num_samples": int(info["num_samples"]), "tars": len(info["tars"]),
              "info_sha256": spec.sha256_file(out / wds.INFO)}
    manifest["webdataset"] = record
    spec.write_json_atomic(root / spec.MANIFEST, manifest)
    return record


def cli_add_arguments(p) -> None:
    """Arguments of ``xsection export``."""
    p.add_argument("dataset", help="dataset folder (with manifest.json)")
    p.add_argument("--to", required=True, choices=FORMATS, help="output format")
    p.add_argument("--out", required=True, help="output folder (new, empty, or an earlier export, replaced)")
    p.add_argument("--samples-per-tar", type=int, default=wds.MAX_SAMPLES_PER_TAR, metavar="N",
                   help=f"samples per tar shard, 1 to {wds.MAX_SAMPLES_PER_TAR} (default {wds.MAX_SAMPLES_PER_TAR})")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def cli_run(args) -> int:
    """``xsection export``: validate, write the tars, print where they are."""
    info = export_webdataset(Path(args.dataset), Path(args.out), args.samples_per_tar, progress=not args.no_progress)
    print(f"wrote {info['num_samples']} samples in {len(info['tars'])} tar(s) to {args.out} "
          f"({wds.INFO}, {wds.KEY_TO_SHARD})")
    return 0
