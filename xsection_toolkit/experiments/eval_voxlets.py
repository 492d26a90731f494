"""The paper's Table 4: X-Section against Voxlets on the Voxlets tabletop scenes.

``xsection eval-voxlets ROOT (--checkpoint CKPT | --predictions DIR) [--out DIR]`` runs ``xsection reconstruct``
(:mod:`xsection_toolkit.experiments.reconstruct`) on every Voxlets scene under ``ROOT`` (each folder holding
``tsdf.dat``; the layout is in :mod:`xsection_toolkit.dataset_spec.recordings`) with the scene's own foreground
masks, on the scene's ground-truth grid itself (its voxel size; bounds = the whole grid, in the grid's frame), so
every ground-truth voxel is compared with exactly one reconstructed voxel. Each scene is fused twice over the same
frames: depth only (DF, TSDF averaging) and with thickness ("ours": predicted by ``--checkpoint``, or read from
``--predictions DIR/<scene>/<rgb stem>.npz``). Like the paper, one frame per scene by default (``--frames``).

Occupancy: the reconstruction's ``--rule`` (default ``paper``: observed and tsdf < tau); the ground truth:
tsdf < 0 (NaN voxels occupied) in the scene's evaluation region (slices ``k >= floor_height``). Metrics per scene:
IoU = TP / (TP + FP + FN), precision = TP / (TP + FP), recall = TP / (TP + FN).

**IoU convention of the total**: the *mean over scenes* of each scene's IoU, precision and recall (each scene
weighs the same, as a table over eight sequences reads); the pooled figures (TP, FP, FN summed over scenes, so
large scenes weigh more) are printed beside it. The paper does not state which it used.

Reference rows are the paper's published Table 4 (X-Section, ICRA 2021: eight Voxlets scenes on which Mask R-CNN
missed detections; single view): Voxlets IoU 0.622, precision 0.811, recall 0.735; DF 0.234 / 0.695 / 0.261;
X-Section (ResNet 101, DS input) 0.440 / 0.703 / 0.536.

Writes (with ``--out``): ``DIR/<scene>/`` (each scene's reconstruction: mesh, volume, report), ``DIR/table4.md``
and ``DIR/summary.json`` (per-scene and total figures).
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from xsection_toolkit.dataset_spec import recordings
from xsection_toolkit.dataset_spec.files import write_text_atomic

#: The paper's Table 4 (IoU, precision, recall).
PAPER_TABLE4 = {
    "Voxlets (paper)": (0.622, 0.811, 0.735),
    "DF (paper)": (0.234, 0.695, 0.261),
    "X-Section (paper, ResNet 101 DS)": (0.440, 0.703, 0.536),
}
METRICS = ("iou", "precision", "recall")
ROW_NAMES = {"iou": "IoU", "precision": "Precision", "recall": "Recall"}


class EvalVoxletsError(ValueError):
    """Bad input to ``xsection eval-voxlets``; the message names the folder or file."""


def find_scenes(root: Path) -> list[Path]:
    """Scene folders (holding ``tsdf.dat``) under ``root``, sorted by name; ``root`` itself if it is one."""
    root = Path(root)
    if not root.is_dir():
        raise EvalVoxletsError(f"{root}: no such folder")
    if (root / recordings.VOXLETS_TSDF).is_file():
        return [root]
    scenes = sorted(p.parent for p in root.glob(f"*/{recordings.VOXLETS_TSDF}"))
    if not scenes:
        raise EvalVoxletsError(f"{root}: no Voxlets scene (no <scene>/{recordings.VOXLETS_TSDF} below it)")
    return scenes


def eval_voxlets(root: Path, out: Path | None = None, checkpoint: Path | None = None, predictions: Path | None = None,
                 frames: int = 1, rule: str = "paper", device: str = "cpu", truncation_voxels: float = 2.0,
                 progress: bool = True) -> dict:
    """Reconstruct every scene of ``root`` (module docstring) and return ``{"scenes": {name: {"df": m, "ours": m}},
    "total_mean": {...}, "total_pooled": {...}, "convention", "settings"}`` with ``m`` = ``{"iou", "precision",
    "recall", "tp", "fp", "fn"}``; writes ``out`` (if given) and returns the table text under ``"table"``."""
    from tqdm import tqdm

    from xsection_toolkit.experiments.reconstruct import reconstruct

    if (checkpoint is None) == (predictions is None):
        raise EvalVoxletsError("give exactly one of --checkpoint CKPT or --predictions DIR")
    if predictions is not None and not Path(predictions).is_dir():
        raise EvalVoxletsError(f"--predictions {predictions}: no such folder")
    scenes = find_scenes(root)
    results = {}
    with tempfile.TemporaryDirectory(prefix="eval-voxlets-") as scratch:
        base = Path(out) if out is not None else Path(scratch)
        for scene in tqdm(scenes, unit="scene", desc="voxlets scenes", disable=not progress, file=sys.stderr):
            grid = recordings.read_voxlets_grid(scene)
            vs = grid["voxel_size"]
            extent = (np.array(grid["tsdf"].shape) * vs).tolist()
            pred = None
            if predictions is not None:
                pred = Path(predictions) / scene.name
                if not pred.is_dir():
                    raise EvalVoxletsError(f"{pred}: missing (predictions of scene {scene.name}: "
                                           "<rgb stem>.npz with 'thickness')")
            report = reconstruct(scene, base / scene.name, layout="voxlets", predictions=pred, checkpoint=checkpoint,
                                 device=device, frames=frames, voxel_size=vs, truncation_voxels=truncation_voxels,
                                 bounds=[0.0, 0.0, 0.0, *extent], rule=rule, overwrite=True, progress=False)
            m = report["metrics"]
            if not m.get("same_lattice"):
                raise EvalVoxletsError(f"{scene}: the reconstruction grid does not lie on the ground truth's voxels")
            keep = ("iou", "precision", "recall", "tp", "fp", "fn")
            results[scene.name] = {"ours": {k: m[k] for k in keep}, "df": {k: m["df"][k] for k in keep},
                                   "frames_used": report["frames"]["used_stems"]}
    summary = {"scenes": results, "total_mean": _mean(results), "total_pooled": _pooled(results),
               "convention": "total = mean over scenes of the per-scene IoU, precision and recall (pooled: TP, FP, "
                             "FN summed over scenes)",
               "settings": {"frames_per_scene": frames, "rule": rule, "truncation_voxels": truncation_voxels,
                            "thickness": f"checkpoint {checkpoint}" if checkpoint else f"predictions {predictions}"},
               "paper_table4": {k: dict(zip(METRICS, v)) for k, v in PAPER_TABLE4.items()}}
    summary["table"] = format_table(summary)
    if out is not None:
        write_text_atomic(Path(out) / "table4.md", summary["table"])
        write_text_atomic(Path(out) / "summary.json", json.dumps(summary, indent=2, default=float) + "\n")
    return summary


def _mean(results: dict) -> dict:
    return {method: {k: float(np.mean([r[method][k] for r in results.values()])) for k in METRICS}
            for method in ("df", "ours")}


def _pooled(results: dict) -> dict:
    out = {}
    for method in ("df", "ours"):
        tp, fp, fn = (sum(r[method][k] for r in results.values()) for k in ("tp", "fp", "fn"))
        out[method] = {"iou": tp / max(tp + fp + fn, 1), "precision": tp / max(tp + fp, 1),
                       "recall": tp / max(tp + fn, 1)}
    return out


def format_table(summary: dict) -> str:
    """Markdown: the paper's Table 4 layout (rows IoU, precision, recall) with the reference columns and this
    run's totals, then the per-scene figures."""
    mean, pooled = summary["total_mean"], summary["total_pooled"]
    cols = [(name, dict(zip(METRICS, v))) for name, v in PAPER_TABLE4.items()]
    cols += [("DF (this run, mean)", mean["df"]), ("Ours (this run, mean)", mean["ours"]),
             ("DF (pooled)", pooled["df"]), ("Ours (pooled)", pooled["ours"])]
    lines = [f"# Table 4: Voxlets scenes ({len(summary['scenes'])} scenes, {summary['settings']['frames_per_scene']} "
             "frame(s) each)", "", "| | " + " | ".join(c for c, _ in cols) + " |",
             "|---|" + "---|" * len(cols)]
    for k in METRICS:
        lines.append(f"| {ROW_NAMES[k]} | " + " | ".join(f"{v[k]:.3f}" for _, v in cols) + " |")
    lines += ["", "| scene | DF IoU | DF precision | DF recall | Ours IoU | Ours precision | Ours recall |",
              "|---|---|---|---|---|---|---|"]
    for name, r in summary["scenes"].items():
        lines.append(f"| {name} | " + " | ".join(f"{r[m][k]:.3f}" for m in ("df", "ours") for k in METRICS) + " |")
    lines.append("| **total (mean)** | " + " | ".join(f"{mean[m][k]:.3f}" for m in ("df", "ours") for k in METRICS)
                 + " |")
    lines += ["", f"- IoU convention: {summary['convention']}.",
              f"- occupancy: reconstruction rule '{summary['settings']['rule']}'; ground truth tsdf < 0 (NaN occupied) "
              "in each scene's evaluation region (slices k >= floor_height), on the scene's own voxels.",
              f"- thickness: {summary['settings']['thickness']}; reference columns: the paper's published Table 4.", ""]
    return "\n".join(lines)


def eval_voxlets_add_arguments(p) -> None:
    """Add the ``xsection eval-voxlets`` options to the argparse parser ``p``."""
    p.add_argument("root", help="a Voxlets scene folder (tsdf.dat, tsdf_meta.yaml, poses/, images/) or a folder of them")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", metavar="CKPT", help="predict thickness with a trainer checkpoint")
    src.add_argument("--predictions", metavar="DIR", help="thickness per frame: DIR/<scene>/<rgb stem>.npz with "
                     "'thickness' (H,W) float32 m")
    p.add_argument("--out", help="write each scene's reconstruction, table4.md and summary.json here")
    p.add_argument("--frames", type=int, default=1, help="frames fused per scene (default 1, as the paper)")
    p.add_argument("--rule", choices=["paper", "inside"], default="paper",
                   help="occupancy: 'paper' = observed and tsdf < tau, 'inside' = tsdf < 0")
    p.add_argument("--truncation-voxels", type=float, default=2.0, help="tau in voxels (default 2)")
    p.add_argument("--device", default="cpu", help="with --checkpoint: auto, cpu, cuda (default cpu)")
    p.add_argument("--quiet", action="store_true")


def eval_voxlets_run(args) -> int:
    """Run ``xsection eval-voxlets`` with parsed ``args``, print the table; returns the exit status."""
    summary = eval_voxlets(Path(args.root), Path(args.out) if args.out else None,
                           Path(args.checkpoint) if args.checkpoint else None,
                           Path(args.predictions) if args.predictions else None, args.frames, args.rule, args.device,
                           args.truncation_voxels, progress=not args.quiet)
    print(summary["table"])
    return 0
