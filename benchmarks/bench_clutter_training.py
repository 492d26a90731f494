"""Does the amodal silhouette help on occluded crops? Visible against amodal mask input, same data, same seed.

    .venv/bin/python benchmarks/bench_clutter_training.py                 # `make bench-clutter-training`
    .venv/bin/python benchmarks/bench_clutter_training.py --views 4 --max-steps 60   # a quick setting

1. Renders (or reuses: complete shards of the same config are kept) a cluttered synthetic set from
   ``--config`` (default configs/default.yaml) with its clutter section on (1-3 distractors, 0-60 % occlusion,
   no support plane unless the config asks for one), ``--views`` views per object, ``--holdout``
   objects held out whole (split ``test_objects``) and 20 % of the views of the others (``val``): the held-out
   cluttered set.
2. Trains two DS networks from random initialisation on the CPU with the ``small-data`` preset (ResNet-18
   U-Net, augmentation, cosine decay), identical but for ``mask_input``: ``visible`` (the paper's silhouette)
   and ``amodal`` (the whole object, occluded part included).
3. Evaluates both in the layout of the paper's Table 1 on the held-out views and objects: all crops, and those
   occluded by more than ``--occluded-above``. Loss and metrics are over visible object pixels (where thickness
   is defined) in both runs, so the two columns measure the same pixels.

Writes ``benchmarks/results/clutter_training.md`` (or ``--name``) and, under ``--out``, the dataset and the runs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
METRICS = (("rmse", "RMSE (mm)", 1000.0), ("abs_rel", "abs rel", 1.0), ("sq_rel", "sqr rel (mm)", 1000.0),
           ("rmse_log", "RMSE (log)", 1.0))


def render(config_path: Path, out: Path, views: int, holdout: list[str], size: tuple[int, int]) -> dict:
    """Render the missing shards of the held-out cluttered set; returns its config."""
    from xsection_toolkit.dataset_spec.config import load_config
    from xsection_toolkit.pipelines import synthetic

    config = load_config(config_path, {"clutter": {"enabled": True}, "views_per_object": views,
                                       "validation_fraction": 0.2,
                                       "holdout_objects": holdout, "samples_per_shard": 12,
                                       "image": {"width": size[0], "height": size[1]}})
    synthetic.run(config, out, progress=True)
    return config


def train_one(mask_input: str, data: Path, out: Path, epochs: int, max_steps: int | None, threads: int) -> dict:
    from xsection_toolkit.trainer.train import PRESETS, TrainConfig, train

    cfg = TrainConfig.from_dict({**PRESETS["small-data"], "inputs": "ds", "mask_input": mask_input,
                                 "data": [str(data)], "out": str(out), "epochs": epochs, "max_steps": max_steps,
                                 "threads": threads, "num_workers": 0, "progress": False, "seed": 0})
    t0 = time.time()
    summary = train(cfg, overwrite=True)
    summary["wall_s"] = time.time() - t0
    return summary


def evaluate(ckpt: Path, data: Path, split: str, above: float) -> dict:
    """Metrics of ``ckpt`` on ``split``: ``all`` crops and those with ``occluded_fraction > above``."""
    import torch

    from xsection_toolkit.trainer.checkpoint import load_model
    from xsection_toolkit.trainer.data import ShardDataset
    from xsection_toolkit.trainer.metrics import ThicknessMetrics

    model, ck = load_model(ckpt, torch.device("cpu"))
    model.eval()
    ds = ShardDataset(data, split, "ds", inpaint=True, mask_input=ck["config"]["mask_input"])
    if len(ds) == 0:
        return {}
    occ = ds.read_raw(range(len(ds)), ["occluded_fraction"])["occluded_fraction"]
    groups = {"all": ThicknessMetrics(), "occluded": ThicknessMetrics()}
    with torch.no_grad():
        for start in range(0, len(ds), 16):
            idx = list(range(start, min(start + 16, len(ds))))
            x, t, m = ds.get_batch(idx)
            p = model(x).float()
            groups["all"].update(t.numpy(), p.numpy(), m.numpy())
            sel = occ[idx] > above
            if sel.any():
                groups["occluded"].update(t.numpy()[sel], p.numpy()[sel], m.numpy()[sel])
    out = {k: g.compute() for k, g in groups.items()}
    out["n"] = {"all": len(ds), "occluded": int((occ > above).sum())}
    out["mean_occluded_fraction"] = float(occ.mean())
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--config", default=str(ROOT / "configs/default.yaml"))
    p.add_argument("--out", default=str(ROOT / "out/bench-clutter-training"))
    p.add_argument("--views", type=int, default=24, help="views per object (default 24)")
    p.add_argument("--holdout", nargs="+", default=["tomato_soup_can", "mustard_bottle"])
    p.add_argument("--size", type=int, nargs=2, default=(640, 480), metavar=("W", "H"), help="full-frame size")
    p.add_argument("--epochs", type=int, default=40)
    p.add_argument("--max-steps", type=int, default=None, help="cap optimiser steps of each run (quick runs)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a shared CPU)")
    p.add_argument("--occluded-above", type=float, default=0.2)
    p.add_argument("--name", default="clutter_training")
    args = p.parse_args(argv)

    out = Path(args.out)
    t0 = time.time()
    config = render(Path(args.config), out / "data", args.views, args.holdout, tuple(args.size))
    render_s = time.time() - t0
    runs, results = {}, {}
    for mask_input in ("visible", "amodal"):
        runs[mask_input] = train_one(mask_input, out / "data", out / f"run-{mask_input}", args.epochs,
                                     args.max_steps, args.threads)
        results[mask_input] = {s: evaluate(out / f"run-{mask_input}" / "best.pt", out / "data", s,
                                           args.occluded_above) for s in ("val", "test_objects")}
    (out / "results.json").write_text(json.dumps(results, indent=2, default=float))
    lines = [f"- data: `{Path(args.config).relative_to(ROOT)}` with {args.views} views per object at "
             f"{args.size[0]}x{args.size[1]}, clutter {config['clutter']['distractors']} distractors, occlusion "
             f"{config['clutter']['occlusion']}, support plane {config['clutter']['support_plane']}; held-out objects "
             f"{args.holdout}; rendered in {render_s:.0f} s (0 when reused)",
             f"- training: `small-data` preset, DS inputs, seed 0, {args.epochs} epochs"
             + (f", at most {args.max_steps} steps" if args.max_steps else "") + "; wall "
             + ", ".join(f"{k} {v['wall_s']:.0f} s ({v['step']} steps)" for k, v in runs.items()), ""]
    for split in ("val", "test_objects"):
        r = {k: results[k][split] for k in results}
        if not all(r.values()):
            continue
        n = r["visible"]["n"]
        lines += [f"### {split}: {n['all']} crops (mean occluded fraction {r['visible']['mean_occluded_fraction']:.2f}), "
                  f"{n['occluded']} occluded by more than {args.occluded_above:.0%}", "",
                  "| metric | visible, all | amodal, all | visible, occluded | amodal, occluded |",
                  "|---|---|---|---|---|"]
        for key, label, scale in METRICS:
            cells = [r[k][g].get(key, float("nan")) * scale if n[g] else float("nan")
                     for g in ("all", "occluded") for k in ("visible", "amodal")]
            lines.append(f"| {label} | " + " | ".join(f"{c:.3f}" for c in cells) + " |")
        lines.append("")
    write_result(args.name, "Clutter training: visible against amodal silhouette input on held-out cluttered crops",
                 lines)
    return 0


if __name__ == "__main__":
    sys.exit(main())
