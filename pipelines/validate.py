"""Check a dataset folder against the shard spec: manifest, file and content checksums, shapes, dtypes, value ranges,
NaNs, and the invariants between fields (thickness and depth against the mask; where present, mask <= amodal_mask,
the occluded fraction against the masks and the order of the solid intervals in layers)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from xsection_toolkit.dataset_spec import files
from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.pipelines.dataset_preview import shard_clipped_fraction

#: A sample whose mask has more than this fraction of pixels with thickness 0 is reported: thickness is
#: resampled over object pixels only, so a closed, aligned object has thickness on all of its mask (open
#: meshes, inside-out meshes and misaligned real poses leave gaps).
MAX_THICKNESS_GAP = 0.10
#: A synthetic sample needs depth > 0 on at least this fraction of its mask (edge holes are simulated, a
#: missing object is not).
MIN_DEPTH_ON_OBJECT = 0.5
#: ``occluded_fraction`` is measured on the full frame, the masks are crops: their ratios agree to within this
#: (resampling moves edge pixels; an occluded fraction misread or misrecorded is off by much more).
OCCLUSION_TOLERANCE = 0.1
#: Median disagreement allowed between layer 0 and depth (entry) / depth + thickness (exit) on the mask, metres
#: (they are the same render resampled by the same rule; depth noise, when configured, stays well below it).
LAYER_TOLERANCE_M = 0.005
#: Per pixel, layer 0's length (exit - entry) and thickness are the same noise-free render resampled by the same
#: weights, so this percentile of their disagreement on the mask must stay within LAYER_TOLERANCE_M (only crop
#: pixels where resampling falls back to the nearest stack may differ).
LAYER_PERCENTILE = 99.0
#: RGB exposure (warnings, not problems: a real camera's frames may be bright): the dataset's median fraction of
#: crop pixels at 255 in some channel, and the share of crops more than MAX_CLIPPED_CROP clipped, above which
#: the crops are reported as burnt out (pipelines/dataset_preview.py, clipped_fraction; BENCHMARKS.md, exposure).
MAX_CLIPPED_MEDIAN = 0.02
MAX_CLIPPED_CROP = 0.20
MAX_CLIPPED_CROPS_SHARE = 0.05


@dataclass
class Report:
    """What :func:`validate_dataset` found: problems (the dataset fails) and warnings, one line each."""

    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    shards: int = 0
    samples: int = 0

    @property
    def ok(self) -> bool:
        """True when there is no problem."""
        return not self.problems


def validate_dataset(root: Path, checksums: bool = True) -> Report:
    """Every problem is reported as ``<file>: <field>: <what>``; nothing stops at the first one."""
    import h5py

    root = Path(root)
    report = Report()
    try:
        manifest = spec.read_manifest(root)
    except spec.SpecError as exc:
        report.problems.append(str(exc))
        return report
    cw, ch = manifest["crop_width"], manifest["crop_height"]
    n_objects = len(manifest["object_names"])
    listed = set()
    clipped: list[tuple[str, np.ndarray]] = []  # (shard, (N,) clipped fraction of its crops)
    holder: dict = {}  # sample_index, and "items <attribute>", -> the shard that holds it
    for entry in manifest["shards"]:
        path = root / spec.SHARD_DIR / entry["file"]
        listed.add(path.name)
        where = str(path)
        index = spec.shard_index_of(path.name)
        if index is None:
            report.problems.append(f"{where}: file name is not {spec.shard_name(0).replace('00000', 'NNNNN')}: "
                                   f"which shard it is cannot be checked")
        if not path.exists():
            report.problems.append(f"{where}: listed in the manifest but missing")
            continue
        if checksums and spec.sha256_file(path) != entry["sha256"]:
            report.problems.append(f"{where}: sha256 differs from the manifest (file changed or corrupt)")
        try:
            h5 = h5py.File(path, "r")
        except OSError as exc:
            report.problems.append(f"{where}: not a readable HDF5 file ({exc})")
            continue
        with h5:
            report.shards += 1
            if checksums:
                _check_content(h5, where, report)
            n = int(h5.attrs.get("num_samples", -1))
            if n != entry["num_samples"]:
                report.problems.append(f"{where}: attribute num_samples={n}, manifest says {entry['num_samples']}")
            if h5.attrs.get("spec_version") != spec.SPEC_VERSION:
                report.problems.append(f"{where}: attribute spec_version={h5.attrs.get('spec_version')}")
            for name in spec.FILE_ATTRS:
                if name not in h5.attrs:
                    report.problems.append(f"{where}: missing file attribute '{name}'")
            report.samples += max(n, 0)
            _check_identity(h5, index, manifest.get("config_hash"), holder, where, report)
            before = len(report.problems)
            optional = [f for f in spec.OPTIONAL_FIELDS if f.name in h5]
            for f in spec.FIELDS + tuple(optional):
                _check_field(h5, f, n, cw, ch, n_objects, where, report)
            if len(report.problems) == before and n > 0:  # per-sample checks need well-formed fields
                _check_samples(h5, manifest.get("source"), where, report)
                _check_optional(h5, where, report)
                clipped.append((where, shard_clipped_fraction(h5)))
            if "split" in h5:
                splits = h5["split"][()]
                counts = spec.split_counts(splits)
                if counts != entry["splits"]:
                    report.problems.append(f"{where}: split counts {counts}, manifest says {entry['splits']}")
    _check_exposure(clipped, root, report)
    listed_total = sum(e["num_samples"] for e in manifest["shards"])
    if "num_samples" in manifest and manifest["num_samples"] != listed_total:
        report.problems.append(f"{root / spec.MANIFEST}: num_samples={manifest['num_samples']}, "
                               f"its shards hold {listed_total}")
    extra = sorted(p.name for p in (root / spec.SHARD_DIR).glob("*.h5") if p.name not in listed)
    if extra:
        report.warnings.append(f"{root / spec.SHARD_DIR}: shards not in the manifest (rerun to finish): {extra}")
    stale = sorted(p.name for p in (root / spec.SHARD_DIR).glob(f"*{files.TMP_MARKER}*"))
    if stale:
        report.warnings.append(f"{root / spec.SHARD_DIR}: temporary files of an interrupted run: {stale}")
    if manifest.get("format") == "bop":  # xsection scenes: the scene folders beside the chunk markers
        from xsection_toolkit.dataset_spec.bop import check_layout

        report.problems += check_layout(root, manifest)
    if not manifest.get("complete", True):
        report.warnings.append(f"{root / spec.MANIFEST}: dataset incomplete "
                               f"({manifest['num_samples']} of {manifest.get('planned_samples')} samples)")
    return report


def _check_exposure(clipped: list[tuple[str, np.ndarray]], root: Path, report: Report) -> None:
    """Warn when the crops' RGB is burnt out: the median clipped fraction over the dataset above
    ``MAX_CLIPPED_MEDIAN``, or more than ``MAX_CLIPPED_CROPS_SHARE`` of the crops over ``MAX_CLIPPED_CROP``."""
    if not clipped:
        return
    fractions = np.concatenate([f for _, f in clipped])
    if not fractions.size:
        return
    median = float(np.median(fractions))
    if median > MAX_CLIPPED_MEDIAN:
        report.warnings.append(f"{root}: 'rgb': median {median:.1%} of a crop's pixels at 255 (over "
                               f"{MAX_CLIPPED_MEDIAN:.0%}): the exposure burns out (lights.exposure, lights.key)")
    over = fractions > MAX_CLIPPED_CROP
    if over.mean() > MAX_CLIPPED_CROPS_SHARE:
        worst = [f"{where} row {int(np.argmax(f))} ({f.max():.0%})" for where, f in clipped if f.size and
                 f.max() > MAX_CLIPPED_CROP][:3]
        report.warnings.append(f"{root}: 'rgb': {int(over.sum())} of {over.size} crops have more than "
                               f"{MAX_CLIPPED_CROP:.0%} of their pixels at 255 (worst: {', '.join(worst)})")


def _check_identity(h5, index: int | None, config_hash: str | None, holder: dict, where: str,
                    report: Report) -> None:
    """The shard is the one its name and the manifest say: its index, items and config, and neither its items nor
    any of its samples are held by another shard too (``holder`` gathers them over the manifest's shards)."""
    for problem in spec.identity_problems(h5, index):
        report.problems.append(f"{where}: {problem}")
    items = h5.attrs.get("items")
    if items is not None:
        # Without the job the validator cannot say which items a name stands for, but no two shards hold the same.
        items = items.decode() if isinstance(items, bytes) else str(items)
        other = holder.setdefault(f"items {items}", where)
        if other != where:
            report.problems.append(f"{where}: attribute 'items' {items} is also the attribute of {other}")
    stored = h5.attrs.get("config_hash")
    if config_hash is not None and stored is not None and stored != config_hash:
        report.problems.append(f"{where}: attribute 'config_hash' {str(stored)[:12]}... differs from the manifest's "
                               f"{str(config_hash)[:12]}... (a shard of another config)")
    if "sample_index" not in h5 or h5["sample_index"].ndim != 1:
        return
    twice = []
    for i in h5["sample_index"][()].tolist():
        if i < 0:
            continue  # not a global index (a pipeline that has none)
        if i in holder:
            twice.append((i, holder[i]))
        else:
            holder[i] = where
    for i, other in twice[:1]:
        more = f" (and {len(twice) - 1} more samples)" if len(twice) > 1 else ""
        report.problems.append(f"{where}: 'sample_index' {i} also in {other}{more}")


def _check_content(h5, where: str, report: Report) -> None:
    """Compare each field's data with the digest ``write_shard`` stored from the arrays it wrote."""
    try:
        bad = spec.content_mismatches(h5)
    except (OSError, KeyError, ValueError) as exc:
        report.problems.append(f"{where}: data unreadable ({exc})")
        return
    for name in bad:
        if name != "content_sha256" and name not in h5:
            continue  # a missing dataset is reported once, by the field check
        if name == "content_sha256":
            report.problems.append(f"{where}: 'content_sha256' missing or inconsistent with 'field_sha256' "
                                   f"(not written by this writer, or attributes changed)")
        else:
            report.problems.append(f"{where}: '{name}': data differ from the content checksum written with the "
                                   f"shard (changed or corrupt)")


def _check_field(h5, f: spec.Field, n: int, cw: int, ch: int, n_objects: int, where: str, report: Report) -> None:
    if f.name not in h5:
        report.problems.append(f"{where}: missing dataset '{f.name}'")
        return
    ds = h5[f.name]
    if f.dtype == "json":
        if ds.shape != (n,):
            report.problems.append(f"{where}: '{f.name}' has shape {ds.shape}, expected ({n},)")
        return
    layers = None
    if "L" in f.shape:  # the shard's own number of layers, at least 2
        layers = ds.shape[1] if len(ds.shape) == 1 + len(f.shape) and ds.shape[1] >= 2 else "L >= 2"
    want = (n, *spec.field_shape(f, cw, ch, layers))
    if ds.shape != want:
        report.problems.append(f"{where}: '{f.name}' has shape {ds.shape}, spec says {want}")
        return
    if ds.dtype != np.dtype(f.dtype):
        report.problems.append(f"{where}: '{f.name}' has dtype {ds.dtype}, spec says {f.dtype}")
        return
    data = ds[()]
    if data.dtype.kind == "f":
        bad = ~np.isfinite(data)
        if f.name in ("align_median_m", "align_p90_m"):
            bad = np.isinf(data)
        if bad.any():
            rows = np.unique(np.nonzero(bad)[0])[:5].tolist()
            report.problems.append(f"{where}: '{f.name}' has NaN/inf in samples {rows}")
            return
    if f.low is not None and data.size and data.min() < f.low:
        rows = np.unique(np.nonzero(data < f.low)[0])[:5].tolist()
        report.problems.append(f"{where}: '{f.name}' below {f.low} in samples {rows} (min {data.min()})")
    if f.high is not None and data.size and data.max() > f.high:
        rows = np.unique(np.nonzero(data > f.high)[0])[:5].tolist()
        report.problems.append(f"{where}: '{f.name}' above {f.high} in samples {rows} (max {data.max()})")
    if f.name == "object_id" and data.size and data.max() >= n_objects:
        report.problems.append(f"{where}: 'object_id' {data.max()} but the manifest lists {n_objects} objects")


def _rows(bad: np.ndarray) -> list[int]:
    return np.flatnonzero(bad)[:5].tolist()


def _check_samples(h5, source: str | None, where: str, report: Report) -> None:
    """Per-sample agreement of thickness and depth with the mask (the crop rule of the shard spec)."""
    mask = h5["mask"][()] > 0
    thick = h5["thickness"][()]
    area = mask.sum(axis=(1, 2))
    empty = area == 0
    if empty.any():
        report.problems.append(f"{where}: 'mask' empty in samples {_rows(empty)}")
    outside = ((thick != 0) & ~mask).sum(axis=(1, 2))
    if outside.any():
        report.problems.append(f"{where}: 'thickness' non-zero outside the mask in samples {_rows(outside > 0)} "
                               f"({int(outside.sum())} px)")
    gap = ((thick == 0) & mask).sum(axis=(1, 2)) / np.maximum(area, 1)
    bad = ~empty & (gap > MAX_THICKNESS_GAP)
    if bad.any():
        report.problems.append(f"{where}: 'thickness' 0 on more than {MAX_THICKNESS_GAP:.0%} of the mask in samples "
                               f"{_rows(bad)} (worst {gap.max():.0%})")
    if source == "synthetic":
        covered = ((h5["depth"][()] > 0) & mask).sum(axis=(1, 2)) / np.maximum(area, 1)
        bad = ~empty & (covered < MIN_DEPTH_ON_OBJECT)
        if bad.any():
            report.problems.append(f"{where}: 'depth' 0 on more than {1 - MIN_DEPTH_ON_OBJECT:.0%} of the mask in "
                                   f"samples {_rows(bad)} (worst {1 - covered[~empty].min():.0%})")


def _check_optional(h5, where: str, report: Report) -> None:
    """Amodal masks contain the masks, occluded fractions match them, layers are ordered intervals whose first
    one is the depth and thickness of the mask."""
    mask = h5["mask"][()] > 0
    if "amodal_mask" in h5:
        amodal = h5["amodal_mask"][()] > 0
        outside = (mask & ~amodal).sum(axis=(1, 2))
        if outside.any():
            report.problems.append(f"{where}: 'mask' 1 where 'amodal_mask' is 0 in samples {_rows(outside > 0)} "
                                   f"({int(outside.sum())} px)")
        if "occluded_fraction" in h5:
            stored = h5["occluded_fraction"][()].astype(np.float64)
            area = amodal.sum(axis=(1, 2))
            crop_fraction = 1.0 - (mask & amodal).sum(axis=(1, 2)) / np.maximum(area, 1)
            bad = (area > 0) & (np.abs(stored - crop_fraction) > OCCLUSION_TOLERANCE)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                report.problems.append(f"{where}: 'occluded_fraction' differs from 1 - mask / amodal_mask by more "
                                       f"than {OCCLUSION_TOLERANCE} in samples {_rows(bad)} (sample {i}: stored "
                                       f"{stored[i]:.2f}, masks {crop_fraction[i]:.2f})")
    elif "occluded_fraction" in h5:
        report.problems.append(f"{where}: 'occluded_fraction' without 'amodal_mask' (written together)")
    if "layers" in h5:
        _check_layers(h5["layers"][()], mask, h5["depth"][()], h5["thickness"][()], where, report)


def _check_layers(layers: np.ndarray, mask: np.ndarray, depth: np.ndarray, thickness: np.ndarray, where: str,
                  report: Report) -> None:
    """Check layers (N, L, 2, H, W) float32 m; mask (N, H, W) bool; depth, thickness (N, H, W) float32 m."""
    entry, exit_ = layers[:, :, 0], layers[:, :, 1]  # (N, L, H, W)
    present = (entry > 0) | (exit_ > 0)
    reversed_ = present & ((entry > exit_) | (entry <= 0))
    if reversed_.any():
        per = reversed_.sum(axis=(1, 2, 3))
        report.problems.append(f"{where}: 'layers' entry > exit in samples {_rows(per > 0)} "
                               f"({int(per.sum())} intervals)")
    later = present[:, 1:]
    crossed = later & present[:, :-1] & (entry[:, 1:] < exit_[:, :-1])
    if crossed.any():
        per = crossed.any(axis=1).sum(axis=(1, 2))
        report.problems.append(f"{where}: 'layers' intervals out of order or overlapping in samples "
                               f"{_rows(per > 0)} ({int(per.sum())} px)")
    gap = later & ~np.logical_and.accumulate(present, axis=1)[:, :-1]
    if gap.any():
        per = gap.any(axis=1).sum(axis=(1, 2))
        report.problems.append(f"{where}: 'layers' interval after an empty one (zeros must follow the last) in "
                               f"samples {_rows(per > 0)} ({int(per.sum())} px)")
    area = mask.sum(axis=(1, 2))
    has0 = present[:, 0] & mask
    missing = 1.0 - has0.sum(axis=(1, 2)) / np.maximum(area, 1)
    bad = (area > 0) & (missing > MAX_THICKNESS_GAP)
    if bad.any():
        report.problems.append(f"{where}: 'layers' no interval on more than {MAX_THICKNESS_GAP:.0%} of the mask in "
                               f"samples {_rows(bad)} (worst {missing[bad].max():.0%})")
    off, length_off = np.zeros(len(mask)), np.zeros(len(mask))
    for i in np.flatnonzero(~bad & (area > 0)):
        on = has0[i] & (depth[i] > 0) & (thickness[i] > 0)
        if on.any():
            off[i] = max(np.median(np.abs(entry[i, 0][on] - depth[i][on])),
                         np.median(np.abs(exit_[i, 0][on] - (depth[i][on] + thickness[i][on]))))
        solid = has0[i] & (thickness[i] > 0)
        if solid.any():
            # Noise-free on both sides (depth noise aside), so per pixel: a mesh whose first exit is not the
            # solid's leaves a quarter of the mask off while the median stays 0.
            length = exit_[i, 0][solid] - entry[i, 0][solid]
            length_off[i] = np.percentile(np.abs(length - thickness[i][solid]), LAYER_PERCENTILE)
    wrong = off > LAYER_TOLERANCE_M
    if wrong.any():
        report.problems.append(f"{where}: 'layers' layer 0 differs from 'depth' / 'depth' + 'thickness' on the "
                               f"mask by more than {LAYER_TOLERANCE_M * 1000:g} mm (median) in samples "
                               f"{_rows(wrong)} (worst {off.max() * 1000:.1f} mm)")
    wrong = length_off > LAYER_TOLERANCE_M
    if wrong.any():
        report.problems.append(f"{where}: 'layers' layer 0 length (exit - entry) differs from 'thickness' by more "
                               f"than {LAYER_TOLERANCE_M * 1000:g} mm on more than {100 - LAYER_PERCENTILE:g} % of "
                               f"the mask ({LAYER_PERCENTILE:g}th percentile) in samples {_rows(wrong)} (worst "
                               f"{length_off.max() * 1000:.1f} mm)")


def cli_add_arguments(p) -> None:
    """Arguments of ``xsection validate``."""
    p.add_argument("dataset", help="dataset folder (with manifest.json)")
    p.add_argument("--no-checksums", action="store_true", help="skip sha256 checks (faster on big datasets)")


def cli_run(args) -> int:
    """``xsection validate``: print the report; exit 1 on any problem."""
    report = validate_dataset(Path(args.dataset), checksums=not args.no_checksums)
    for w in report.warnings:
        print(f"warning: {w}")
    for p in report.problems:
        print(f"problem: {p}")
    status = "OK" if report.ok else f"INVALID ({len(report.problems)} problems)"
    print(f"{args.dataset}: {status}: {report.shards} shards, {report.samples} samples checked")
    return 0 if report.ok else 1
