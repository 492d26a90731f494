"""2-D evaluation of a checkpoint on a dataset split: the paper's Table 1 (baseline vs model), JSON, sample grid.

The baseline predicts one constant everywhere: the mean thickness over the object pixels of the **training** split
(paper, "2D Evaluation"). By default it is the value stored in the checkpoint at training time (the train split of
the run's own data, i.e. the fine-tuning data for a fine-tuned model); ``baseline_data`` recomputes it from other
folders' train split. Depth holes are inpainted first (``inpaint=True``, test-time preprocessing).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Sequence

import numpy as np

from xsection_toolkit.dataset_spec.files import write_text_atomic
from xsection_toolkit.trainer import checkpoint as ckpt_io
from xsection_toolkit.trainer.data import ShardDataset, make_loader
from xsection_toolkit.trainer.metrics import ThicknessMetrics, format_table
from xsection_toolkit.trainer.plots import reliability_plot, sample_grid, write_png
from xsection_toolkit.trainer.train import pick_device, validate


def baseline_metrics(dataset: ShardDataset, mean_thickness: float) -> dict:
    """The four metrics of the constant prediction ``mean_thickness`` over ``dataset``'s object pixels."""
    acc = ThicknessMetrics()
    for shard in range(len(dataset.paths)):
        rows = dataset.rows[dataset.shard_of == shard]
        if rows.size:
            h5 = dataset._h5(shard)
            t, m = h5["thickness"][()][rows], h5["mask"][()][rows]
            acc.update(t, np.full_like(t, mean_thickness), m)
    return acc.compute()


def evaluate_checkpoint(checkpoint: str | os.PathLike, data: Sequence[str | os.PathLike], split: str = "val",
                        inpaint: bool = True, batch_size: int = 50, num_workers: int = 2, device: str = "auto",
                        baseline: float | None = None, baseline_data: Sequence[str | os.PathLike] | None = None,
                        out_json: str | os.PathLike | None = None, out_png: str | os.PathLike | None = None,
                        num_samples: int = 6, max_batches: int | None = None, progress: bool = True) -> dict:
    """Evaluate ``checkpoint`` on the ``split`` of ``data``; returns the JSON-able result dict.

    Result: ``{"table": str, "columns": {"Baseline": metrics, "<model>": metrics}, "baseline_thickness_m",
    "checkpoint", "data", "split", "inpaint", "pixels"}``; metrics dicts have abs_rel, sq_rel, rmse, rmse_log.
    A model with an uncertainty head adds ``"calibration"`` (``metrics.CalibrationMetrics``: fractions within 1
    and 2 predicted sigmas against the family's expected ones, and the reliability curve); with ``out_png`` the
    reliability plot goes beside it as ``<stem>-reliability.png`` and the sample grid gains a sigma column.
    """
    dev = pick_device(device)
    model, ckpt = ckpt_io.load_model(checkpoint, dev)
    cfg = model.config()
    ds = ShardDataset(list(data), split, cfg["inputs"], inpaint=inpaint,
                      imagenet_norm=bool(ckpt["config"].get("imagenet_norm", False)),
                      mask_input=ckpt["config"].get("mask_input") or "visible")
    if len(ds) == 0:
        raise ValueError(f"{list(map(str, data))}: no samples in the {split!r} split")
    if baseline is None:
        baseline = (ShardDataset(list(baseline_data), "train", cfg["inputs"]).mean_object_thickness()
                    if baseline_data else float(ckpt["train_mean_thickness"]))
    loader = make_loader(ds, batch_size=batch_size, num_workers=num_workers)
    res = validate(model, loader, dev, amp=dev.type == "cuda", max_batches=max_batches, progress=progress,
                   keep=num_samples if out_png else 0)
    name = f"X-Section {cfg['backbone']} {cfg['inputs'].upper()}" + (" U-Net" if cfg.get("decoder") == "unet" else "")
    columns = {"Baseline": baseline_metrics(ds, baseline), name: {k: res[k] for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "pixels")}}
    table = format_table(columns, title=f"2-D evaluation, {split} split of {', '.join(map(str, data))} "
                                        f"({res['pixels']} object pixels; thickness in metres)")
    result = {"table": table, "columns": columns, "baseline_thickness_m": baseline, "checkpoint": str(checkpoint),
              "data": [str(d) for d in data], "split": split, "inpaint": inpaint, "pixels": res["pixels"],
              "val_loss": res["loss"]}
    if "calibration" in res:
        cal = res["calibration"]
        result["calibration"] = cal
        result["table"] += (f"\ncalibration ({cal['family']}): {100 * cal['within_1sigma']:.1f} % of pixels within "
                            f"1 sigma (calibrated: {100 * cal['expected_1sigma']:.1f} %), "
                            f"{100 * cal['within_2sigma']:.1f} % within 2 sigma "
                            f"({100 * cal['expected_2sigma']:.1f} %); mean sigma {cal['mean_sigma_m'] * 1000:.1f} mm")
    if out_json:
        write_text_atomic(out_json, json.dumps(result, indent=2))
    if out_png and "samples" in res:
        s = res["samples"]
        k = len(s["pred"])
        depth = ds.read_raw(range(k), ["depth"])["depth"]
        write_png(out_png, sample_grid(depth, s["mask"], s["thickness"], s["pred"], sigma=s.get("sigma")))
    if out_png and "calibration" in result:
        out_png = Path(out_png)
        reliability_plot(result["calibration"], out_png.with_name(out_png.stem + "-reliability.png"),
                         title=f"{split} split")
    ds.close()
    return result


HELD_OUT_SPLITS = ("val", "test_objects")


def present_splits(data: Sequence[str | os.PathLike], splits: Sequence[str] = HELD_OUT_SPLITS) -> list[str]:
    """Those of ``splits`` that hold at least one sample in ``data`` (the split counts of the HDF5 manifests, or
    of an exported WebDataset folder's ``info.json``)."""
    from xsection_toolkit.dataset_spec import shards as spec
    from xsection_toolkit.dataset_spec import webdataset as wds_spec

    have = set()
    for root in data:
        root = Path(root)
        entries = (wds_spec.read_info(root)["tars"] if wds_spec.is_webdataset(root)
                   else spec.read_manifest(root)["shards"])
        for entry in entries:
            have.update(k for k, v in entry["splits"].items() if v)
    return [s for s in splits if s in have]


def evaluate_splits(checkpoint: str | os.PathLike, data: Sequence[str | os.PathLike],
                    splits: Sequence[str] | None = None, out_dir: str | os.PathLike | None = None,
                    num_samples: int = 6, **kwargs) -> dict[str, dict]:
    """:func:`evaluate_checkpoint` on each of ``splits`` (default: the held-out views ``val`` and the held-out
    objects ``test_objects``, those present); ``out_dir`` gets ``eval-<split>.json`` / ``.png``. Returns
    split -> result."""
    splits = list(splits) if splits else present_splits(data)
    if not splits:
        raise ValueError(f"{list(map(str, data))}: no held-out samples (neither a 'val' nor a 'test_objects' split)")
    out = {}
    for split in splits:
        base = Path(out_dir) if out_dir else None
        out[split] = evaluate_checkpoint(checkpoint, data, split=split, num_samples=num_samples,
                                         out_json=base / f"eval-{split}.json" if base else None,
                                         out_png=base / f"eval-{split}.png" if base and num_samples else None,
                                         **kwargs)
    return out
