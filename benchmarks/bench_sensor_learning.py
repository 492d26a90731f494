"""What a sensor model buys: the 400-step recipe trained on clean depth against on a sensor's depth, both tested on
that sensor's depth.

    .venv/bin/python benchmarks/bench_sensor_learning.py --clean CLEAN --noisy NOISY --out RUNS --sensor kinect_v1
    .venv/bin/python benchmarks/bench_sensor_learning.py ... --seeds 0 1 2 --set threads=1

``CLEAN`` and ``NOISY`` are the same config rendered twice, without and with a ``sensor`` section (a folder
without ``manifest.json`` is rendered first, from ``--config`` with ``sensor: {model: --sensor}`` for ``NOISY``).
The sensor model draws from its own stream, so both sets hold the same scenes, masks and thickness, and differ
only in depth; the script checks this before it trains. Each training is the 400-step recipe of
``benchmarks/bench_recipe.py`` (``small-data`` preset, ``--inputs ds+scale``), one run at a time; each ``best.pt``
is evaluated on the held-out views (``val``) and objects (``test_objects``) of both sets, with the evaluation's
test-time hole filling (Telea). A run folder that already holds ``best.pt`` is evaluated, not trained again.
Ratios are model / mean-thickness baseline (lower is better); the table goes to
``benchmarks/results/<--name>.md``.
"""

from __future__ import annotations

import argparse
import glob
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_recipe import RATIOS, SPLITS, parse_set, ratios  # noqa: E402
from common import write_result  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TRAIN_SETS = ("clean", "noisy")


def render(config: Path, out: Path, sensor: str | None) -> None:
    """Render ``config`` into ``out`` (with ``sensor: {model: sensor}`` when given) through the CLI."""
    cfg = yaml.safe_load(config.read_text())
    if sensor:
        cfg["sensor"] = {"model": sensor}
        cfg["name"] = f"{cfg.get('name', 'dataset')}-{sensor}"
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "config.yaml"
        path.write_text(yaml.safe_dump(cfg))
        subprocess.run([sys.executable, "-m", "xsection_toolkit.cli", "dataset", "--config", str(path), "--out",
                        str(out), "--quiet"], check=True)


def same_scenes(clean: Path, noisy: Path) -> float:
    """Check both sets hold the same samples, masks and thickness; returns the noisy depth's RMS change (m)."""
    diff, count = 0.0, 0
    a_files = sorted(glob.glob(str(clean / "shards" / "*.h5")))
    b_files = sorted(glob.glob(str(noisy / "shards" / "*.h5")))
    if [Path(f).name for f in a_files] != [Path(f).name for f in b_files] or not a_files:
        raise SystemExit(f"{clean} and {noisy}: different shards; render both from one config")
    for fa, fb in zip(a_files, b_files):
        with h5py.File(fa, "r") as a, h5py.File(fb, "r") as b:
            for key in ("sample_index", "split", "object_id", "mask", "thickness"):
                if not np.array_equal(a[key][...], b[key][...]):
                    raise SystemExit(f"{fb}: field {key!r} differs from {fa}; the sets are not the same scenes")
            da, db = a["depth"][...], b["depth"][...]
            both = (da > 0) & (db > 0)
            diff += float(((da - db)[both].astype(np.float64) ** 2).sum())
            count += int(both.sum())
    return (diff / max(count, 1)) ** 0.5


def train_run(data: Path, out: Path, overrides: dict, seed: int, max_steps: int) -> float | None:
    """Train the recipe on ``data`` into ``out`` unless ``out/best.pt`` exists; returns the wall time or None."""
    from xsection_toolkit.trainer.train import PRESETS, TrainConfig, train

    if (out / "best.pt").is_file():
        return None
    cfg = TrainConfig.from_dict({**PRESETS["small-data"], "inputs": "ds+scale", "max_steps": max_steps,
                                 **overrides, "data": [str(data)], "out": str(out), "seed": seed,
                                 "progress": False})
    t0 = time.time()
    train(cfg, overwrite=True)
    return time.time() - t0


def evaluate(run: Path, sets: dict[str, Path]) -> dict:
    """``{test set: {split: ratios}}`` of ``run/best.pt`` on each set's held-out splits."""
    from xsection_toolkit.trainer.evaluate import evaluate_checkpoint

    out = {}
    for name, data in sets.items():
        out[name] = {}
        for split in SPLITS:
            e = evaluate_checkpoint(run / "best.pt", [str(data)], split=split, num_workers=0, progress=False,
                                    out_json=run / f"eval-{name}-{split}.json")
            out[name][split] = {"ratios": ratios(e), "metrics": list(e["columns"].values())[1],
                                "baseline": e["columns"]["Baseline"]}
    return out


def cell(values: list[float]) -> str:
    return f"{statistics.mean(values):.2f}x" + (f" ({min(values):.2f}-{max(values):.2f})" if len(values) > 1 else "")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--clean", required=True, type=Path, help="dataset folder rendered without a sensor model")
    ap.add_argument("--noisy", required=True, type=Path, help="the same config rendered with --sensor")
    ap.add_argument("--sensor", default="kinect_v1", help="sensor.model of --noisy (label; used to render it)")
    ap.add_argument("--config", type=Path, default=ROOT / "configs/learning-sensor.yaml",
                    help="config a missing dataset folder is rendered from")
    ap.add_argument("--out", required=True, type=Path, help="folder of the runs (<clean|noisy>-s<seed>)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--max-steps", type=int, default=400)
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="TrainConfig override")
    ap.add_argument("--name", default="sensor_learning", help="results file name")
    args = ap.parse_args()
    for folder, sensor in ((args.clean, None), (args.noisy, args.sensor)):
        if not (folder / "manifest.json").is_file():
            print(f"rendering {folder} from {args.config} (sensor {sensor or 'none'})", flush=True)
            render(args.config, folder, sensor)
    rms = same_scenes(args.clean, args.noisy)
    print(f"same scenes; {args.sensor} changes valid depth by {1000 * rms:.1f} mm RMS", flush=True)
    overrides = parse_set(args.set)
    sets = {"clean": args.clean, "noisy": args.noisy}
    results: dict[str, list[dict]] = {t: [] for t in TRAIN_SETS}
    for seed in args.seeds:
        for trained_on in TRAIN_SETS:
            run = args.out / f"{trained_on}-s{seed}"
            wall = train_run(sets[trained_on], run, overrides, seed, args.max_steps)
            r = {"seed": seed, "trained_on": trained_on, "wall_s": wall, "eval": evaluate(run, sets)}
            (run / "sensor_learning.json").write_text(json.dumps(r, indent=2, default=float))
            results[trained_on].append(r)
            print(f"trained on {trained_on}, seed {seed}" + (f" ({wall:.0f} s)" if wall else " (reused)") + ": "
                  + "; ".join(f"tested on {t} {s} RMSE {r['eval'][t][s]['ratios']['rmse']:.2f}x" for t in sets
                              for s in SPLITS), flush=True)
    head = " | ".join(f"{s} {label}" for s in SPLITS for _, label in RATIOS)
    rows = [f"Datasets: clean `{args.clean}`, {args.sensor} `{args.noisy}` (same scenes; valid depth differs by "
            f"{1000 * rms:.1f} mm RMS). 400-step recipe (`small-data`, `--inputs ds+scale`, overrides "
            f"`{json.dumps(overrides)}`), seeds {args.seeds}; mean (range) of model / mean-baseline ratios.", ""]
    for tested_on in ("noisy", "clean"):
        label = args.sensor if tested_on == "noisy" else "clean"
        rows += [f"Tested on {label} depth:", "", f"| trained on | {head} |",
                 "|---|" + "---|" * (len(SPLITS) * len(RATIOS))]
        for trained_on in TRAIN_SETS:
            rs = results[trained_on]
            cells = [cell([r["eval"][tested_on][s]["ratios"][k] for r in rs]) for s in SPLITS for k, _ in RATIOS]
            rows.append(f"| {args.sensor if trained_on == 'noisy' else 'clean'} | " + " | ".join(cells) + " |")
        rows.append("")
    write_result(args.name, f"Training with the {args.sensor} sensor model against clean depth", rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
