"""The whole loop on the embedded default, end to end in minutes on a laptop-class CPU.

1. render a small synthetic dataset (``configs/default.yaml``, fewer views);
2. train the X-Section network briefly (ResNet-18, DS input) and evaluate it (the paper's Table 1);
3. render a tabletop sequence (embedded objects on a table, a camera orbit);
4. predict per-object thickness on every frame and compose full frames;
5. fuse the sequence with DF, predicted and ground-truth thickness (the paper's Table 3 and Figure 8).

Everything lands in ``OUT/`` with ``OUT/REPORT.md`` on top. Each step is skipped when its output exists, so
an interrupted demo continues where it stopped.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path


@dataclass
class DemoConfig:
    """Sizes of the demo: views per object, image size (pixels), training steps, batch size, learning rate,
    tabletop frames, render threads (None: all) and whether to show progress bars."""

    views_per_object: int = 16
    image_width: int = 640
    image_height: int = 480
    train_steps: int = 400
    batch_size: int = 16
    lr: float = 3e-4
    frames: int = 50
    threads: int | None = None
    progress: bool = True


def run_demo(out: Path, cfg: DemoConfig = DemoConfig(), renderer=None) -> dict:
    """The whole loop; ``renderer``: an open Blender session to render with (default: one for the call)."""
    from xsection_toolkit.blender_addon.renderer import session

    with session(renderer) as renderer:
        return _run_demo(Path(out), cfg, renderer)


def _run_demo(out: Path, cfg: DemoConfig, renderer) -> dict:
    from tqdm import tqdm

    from xsection_toolkit.dataset_spec.config import load_config
    from xsection_toolkit.dataset_spec.sequence import load_description, load_frames
    from xsection_toolkit.experiments.fusion_eval import evaluate_sequence
    from xsection_toolkit.pipelines import synthetic
    from xsection_toolkit.pipelines.tabletop import TabletopConfig, render_sequence
    from xsection_toolkit.trainer.checkpoint import load_model
    from xsection_toolkit.trainer.evaluate import evaluate_checkpoint
    from xsection_toolkit.trainer.predict import masks_from_instance, predict_frame, save_prediction
    from xsection_toolkit.trainer.train import TrainConfig, train

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    size = {"width": cfg.image_width, "height": cfg.image_height}

    # 1. dataset
    data = out / "dataset"
    # The embedded default (configs/default.yaml) with the demo's size; the defaults live in the package.
    config = load_config(None, {"name": "demo", "views_per_object": cfg.views_per_object, "image": size,
                                "samples_per_shard": 32,
                                "background": {"type": "procedural", "count": 32, "holes": True}})
    dataset_report = synthetic.run(config, data, progress=cfg.progress, renderer=renderer)

    # 2. training and 2-D evaluation
    run = out / "run"
    if not (run / "last.pt").exists() or _steps_done(run) < cfg.train_steps:
        tc = TrainConfig(data=[str(data)], out=str(run), backbone="resnet18", inputs="ds", pretrained=None,
                         epochs=10**6, max_steps=cfg.train_steps, lr=cfg.lr, batch_size=cfg.batch_size,
                         num_workers=0, threads=cfg.threads, progress=cfg.progress, seed=0,
                         # The squared log error beside the L2 lowers RMSE(log) and abs rel in short runs
                         # (BENCHMARKS.md, the 400-step recipe): the thin rims are where abs rel is made.
                         loss="l2+log")
        train(tc, resume=(run / "last.pt").exists())
    # The checkpoint of the lowest validation loss: a short run's last step may sit on a spike.
    eval2d = evaluate_checkpoint(run / "best.pt", [data], split="val", num_workers=0, out_json=out / "eval_2d.json",
                                 out_png=out / "eval_2d.png", progress=cfg.progress)

    # 3. tabletop sequence
    seq = render_sequence(TabletopConfig(frames=cfg.frames, width=cfg.image_width, height=cfg.image_height,
                                         render_rgb=True, samples=8), out / "sequence", progress=cfg.progress,
                         renderer=renderer)
    object_ids = [o["instance"] for o in load_description(seq)["objects"]]

    # 4. predictions on every frame (objects only: the table is not an object of the training set)
    pred_dir = out / "predictions"
    pred_dir.mkdir(exist_ok=True)
    model, _ = load_model(run / "best.pt", "cpu")
    frames = list(load_frames(seq, cfg.frames))
    for i, f in enumerate(tqdm(frames, desc="predict", unit="frame", disable=not cfg.progress)):
        path = pred_dir / f"{i:06d}.npz"
        if not path.exists():
            pred = predict_frame(model, f.get("rgb"), f["depth"], masks_from_instance(f["instance"], object_ids), K=f["K"])
            save_prediction(path, pred, f["K"])

    # 5. fusion
    fused = evaluate_sequence(seq, out / "fusion", pred_dir, frames=cfg.frames, progress=cfg.progress)
    report = ["# X-Section demo", "",
              f"Dataset: `{data}` ({dataset_report['num_samples']} crops, {config['views_per_object']} views of each "
              f"embedded object, {cfg.image_width}x{cfg.image_height}); run: `{run}` (ResNet-18, DS input, "
              f"{cfg.train_steps} steps of batch {cfg.batch_size}, random initialisation).", "",
              "## 2-D evaluation (validation split; the paper's Table 1)", "", "```", eval2d["table"], "```", "",
              "![predictions](eval_2d.png)", "", (out / "fusion" / "report.md").read_text().replace("# ", "## ", 1), "",
              "![curves, predicted](fusion/curves_predicted.png)", "", "![curves, ground-truth thickness](fusion/curves_gt_thickness.png)", ""]
    (out / "REPORT.md").write_text("\n".join(report))
    summary = {"eval_2d": eval2d["columns"], "fusion": fused["table"], "report": str(out / "REPORT.md")}
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    return summary


def _steps_done(run: Path) -> int:
    from xsection_toolkit.trainer import checkpoint

    try:  # the checkpoint module's loader runs no code from the file
        return int(checkpoint.load(run / "last.pt").get("step", 0))
    except (OSError, ValueError):  # no run yet, or a file that is no checkpoint: start afresh
        return 0


def add_arguments(p) -> None:
    """Add the ``xsection demo`` options to the argparse parser ``p``."""
    d = DemoConfig()
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    p.add_argument("--views-per-object", type=int, default=d.views_per_object)
    p.add_argument("--train-steps", type=int, default=d.train_steps)
    p.add_argument("--frames", type=int, default=d.frames, help="tabletop frames to render and fuse (default 50)")
    p.add_argument("--small", action="store_true", help="320x240 frames, fewer views and steps (about a minute)")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("--quiet", action="store_true")


def run(args) -> int:
    """Run ``xsection demo`` with parsed ``args``; returns the exit status."""
    cfg = DemoConfig(views_per_object=args.views_per_object, train_steps=args.train_steps, frames=args.frames,
                     threads=args.threads, progress=not args.quiet)
    if args.small:
        cfg.image_width, cfg.image_height, cfg.views_per_object, cfg.train_steps = 320, 240, 6, 120
        cfg.frames = min(cfg.frames, 16)
    summary = run_demo(Path(args.out), cfg)
    print(Path(summary["report"]).read_text())
    return 0
