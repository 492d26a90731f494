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

from . import checkpoint as ckpt_io
from .data import ShardDataset, make_loader
from .metrics import ThicknessMetrics, format_table
from .plots import sample_grid, write_png
from .train import pick_device, validate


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
    """
    dev = pick_device(device)
    model, ckpt = ckpt_io.load_model(checkpoint, dev)
    cfg = model.config()
    ds = ShardDataset(list(data), split, cfg["inputs"], inpaint=inpaint,
                      imagenet_norm=bool(ckpt["config"].get("imagenet_norm", False)))
    if len(ds) == 0:
        raise ValueError(f"{list(map(str, data))}: no samples in the {split!r} split")
    if baseline is None:
        baseline = (ShardDataset(list(baseline_data), "train", cfg["inputs"]).mean_object_thickness()
                    if baseline_data else float(ckpt["train_mean_thickness"]))
    loader = make_loader(ds, batch_size=batch_size, num_workers=num_workers)
    res = validate(model, loader, dev, amp=dev.type == "cuda", max_batches=max_batches, progress=progress,
                   keep=num_samples if out_png else 0)
    name = f"X-Section {cfg['backbone']} {cfg['inputs'].upper()}"
    columns = {"Baseline": baseline_metrics(ds, baseline), name: {k: res[k] for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "pixels")}}
    table = format_table(columns, title=f"2-D evaluation, {split} split of {', '.join(map(str, data))} "
                                        f"({res['pixels']} object pixels; thickness in metres)")
    result = {"table": table, "columns": columns, "baseline_thickness_m": baseline, "checkpoint": str(checkpoint),
              "data": [str(d) for d in data], "split": split, "inpaint": inpaint, "pixels": res["pixels"],
              "val_loss": res["loss"]}
    if out_json:
        out_json = Path(out_json)
        tmp = out_json.with_name(out_json.name + f".tmp-{os.getpid()}")
        tmp.write_text(json.dumps(result, indent=2))
        os.replace(tmp, out_json)
    if out_png and "samples" in res:
        s = res["samples"]
        k = len(s["pred"])
        depth = ds.read_raw(range(k), ["depth"])["depth"]
        write_png(out_png, sample_grid(depth, s["mask"], s["thickness"], s["pred"]))
    ds.close()
    return result
