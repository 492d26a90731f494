"""The 400-step recipe: what ``xsection train --preset small-data --inputs ds+scale --max-steps 400`` learns.

    .venv/bin/python benchmarks/bench_recipe.py --data DATA --out RUNS                       # the preset as it is
    .venv/bin/python benchmarks/bench_recipe.py --data DATA --out RUNS --name lr3e-3 --set lr=3e-3 --set loss=l2
    .venv/bin/python benchmarks/bench_recipe.py --data DATA --out RUNS --seeds 0 1 2 --name preset

``DATA`` is the learning benchmark's longer set (``xsection dataset --config configs/learning-large.yaml``: 1,056
crops of the embedded objects, two objects held out whole). Each run is the CLI's code path (``small-data`` preset,
``--inputs ds+scale``, ``--max-steps``, torch's default threads: one per core), with ``--set FIELD=VALUE`` overrides
of :class:`~xsection_toolkit.trainer.train.TrainConfig` fields (values read as YAML: ``augment={flip: 0.5}``),
one run at a time. ``best.pt`` is evaluated on the held-out views (``val``) and objects (``test_objects``) against
the mean-thickness baseline; ``RUNS/<name>-s<seed>/recipe.json`` keeps figures, ratios and wall time, and the
table of every run under ``RUNS`` (mean and spread over seeds per name) is printed at the end.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SPLITS = ("val", "test_objects")
RATIOS = (("rmse", "RMSE"), ("rmse_log", "RMSE(log)"), ("abs_rel", "abs rel"))


def parse_set(items: list[str]) -> dict:
    """``FIELD=VALUE`` pairs into a dict, values parsed as YAML (numbers, booleans, null, mappings)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"--set {item!r}: expected FIELD=VALUE")
        parsed = yaml.safe_load(value)
        if isinstance(parsed, str):
            try:  # YAML 1.1 reads "3e-3" (no dot) as a string
                parsed = float(parsed)
            except ValueError:
                pass
        out[key.strip()] = parsed
    return out


def ratios(split_eval: dict) -> dict:
    """Model / baseline of each metric of one split's evaluation (lower is better for all three)."""
    cols = list(split_eval["columns"].values())
    base, model = cols[0], cols[1]
    return {k: model[k] / base[k] for k, _ in RATIOS}


def run_one(data: Path, out: Path, overrides: dict, seed: int, max_steps: int) -> dict:
    from xsection_toolkit.trainer.train import PRESETS, TrainConfig, train

    cfg = TrainConfig.from_dict({**PRESETS["small-data"], "inputs": "ds+scale", "max_steps": max_steps,
                                 **overrides, "data": [str(data)], "out": str(out), "seed": seed,
                                 "progress": False})
    t0 = time.time()
    summary = train(cfg, overwrite=True)
    return evaluate_run(data, out, overrides, seed, max_steps, summary["step"], time.time() - t0)


def evaluate_run(data: Path, out: Path, overrides: dict, seed: int, max_steps: int, steps: int, wall: float) -> dict:
    """Evaluate ``out/best.pt`` on both held-out splits; writes and returns ``out/recipe.json``."""
    from xsection_toolkit.trainer.evaluate import evaluate_checkpoint

    evals = {s: evaluate_checkpoint(out / "best.pt", [str(data)], split=s, num_workers=0, progress=False,
                                    out_json=out / f"eval-{s}.json") for s in SPLITS}
    result = {"overrides": overrides, "seed": seed, "max_steps": max_steps, "steps": steps,
              "wall_s": wall, "s_per_step": wall / max(steps, 1),
              "metrics": {s: list(e["columns"].values())[1] for s, e in evals.items()},
              "baseline": {s: e["columns"]["Baseline"] for s, e in evals.items()},
              "ratios": {s: ratios(e) for s, e in evals.items()}}
    (out / "recipe.json").write_text(json.dumps(result, indent=2, default=float))
    return result


def table(runs_dir: Path) -> list[str]:
    """One row per run name under ``runs_dir``: mean (and min-max over seeds) of the ratios to the baseline."""
    by_name: dict[str, list[dict]] = {}
    for f in sorted(runs_dir.glob("*/recipe.json")):
        name = f.parent.name.rsplit("-s", 1)[0]
        by_name.setdefault(name, []).append(json.loads(f.read_text()))
    head = " | ".join(f"{s} {label}" for s in SPLITS for _, label in RATIOS)
    lines = [f"| run | overrides | seeds | s/step | {head} |", "|---|---|---|---|" + "---|" * (len(SPLITS) * len(RATIOS))]
    for name, rs in by_name.items():
        cells = []
        for s in SPLITS:
            for k, _ in RATIOS:
                v = [r["ratios"][s][k] for r in rs]
                cells.append(f"{statistics.mean(v):.2f}x" + (f" ({min(v):.2f}-{max(v):.2f})" if len(v) > 1 else ""))
        sps = statistics.mean(r["s_per_step"] for r in rs)
        lines.append(f"| {name} | `{json.dumps(rs[0]['overrides'])}` | {','.join(str(r['seed']) for r in rs)} | "
                     f"{sps:.2f} | " + " | ".join(cells) + " |")
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="dataset folder (configs/learning-large.yaml rendered)")
    ap.add_argument("--out", required=True, help="folder of the runs (one sub-folder per name and seed)")
    ap.add_argument("--name", default="preset", help="run name (folder <name>-s<seed>)")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="TrainConfig override")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--max-steps", type=int, default=400)
    ap.add_argument("--table", action="store_true", help="train nothing: print the table of the runs under --out")
    ap.add_argument("--evaluate-only", action="store_true",
                    help="train nothing: evaluate the best.pt of each named run again (after an evaluation change)")
    args = ap.parse_args()
    out = Path(args.out)
    if args.evaluate_only:
        for seed in args.seeds:
            run = out / f"{args.name}-s{seed}"
            old = json.loads((run / "recipe.json").read_text())
            evaluate_run(Path(args.data), run, old["overrides"], seed, old["max_steps"], old["steps"], old["wall_s"])
    elif not args.table:
        overrides = parse_set(args.set)
        for seed in args.seeds:
            r = run_one(Path(args.data), out / f"{args.name}-s{seed}", overrides, seed, args.max_steps)
            print(f"{args.name} seed {seed}: {r['steps']} steps, {r['wall_s']:.0f} s; " + "; ".join(
                f"{s} " + ", ".join(f"{label} {r['ratios'][s][k]:.2f}x" for k, label in RATIOS) for s in SPLITS),
                flush=True)
    print("\n".join(table(out)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
