"""argparse front ends of ``xsection train | eval | predict``.

Each subcommand is a ``<name>_add_arguments(parser)`` + ``<name>_run(args)`` pair (``train``, ``evaluate``,
``predict``), as ``xsection_toolkit.cli`` looks them up; ``COMMANDS`` lists them as ``(help, add_arguments, run)``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path


# -- train ----------------------------------------------------------------------------------------------------
def _positive_int(text: str) -> int:
    """An argparse type: an integer of at least 1 (argparse names the flag in its error)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def train_add_arguments(p: argparse.ArgumentParser) -> None:
    """Flags of ``xsection train``; every flag left out keeps the config file's value, else the paper default."""
    from xsection_toolkit.trainer.train import TrainConfig

    d = TrainConfig()
    p.description = ("Train the X-Section thickness network on shard datasets (train split; validation on the val "
                     "split after every epoch). Writes last.pt, best.pt (lowest val loss), metrics.csv, curves.png "
                     "and config.json to --out. Paper defaults: 40 epochs, Adam lr 1e-5, batch 50, ImageNet "
                     "encoder. Fine-tune on real data with --init-from RUN/best.pt --data YCBV_DIR --epochs 10.")
    p.add_argument("--config", metavar="FILE", help="YAML or JSON file with TrainConfig fields (e.g. data, epochs, lr); "
                   "flags given on the command line override it")
    p.add_argument("--data", nargs="+", metavar="DIR", help="dataset folder(s) with manifest.json; several are concatenated "
                   "(e.g. synthetic + YCB-Video-aligned)")
    p.add_argument("--val-data", nargs="+", metavar="DIR", help="folder(s) whose 'val' split validates (default: --data)")
    p.add_argument("--out", metavar="DIR", help=f"run folder (default {d.out})")
    p.add_argument("--backbone", choices=("resnet18", "resnet34", "resnet50", "resnet101"),
                   help="ResNet encoder (default resnet50, or the --init-from checkpoint's)")
    p.add_argument("--inputs", choices=("ds", "rgbd", "ds+scale", "rgbd+scale"),
                   help="ds = depth + silhouette, rgbd = RGB + depth; '+scale': the same in crop pixels, the network "
                        "predicts scale-free thickness converted to metres with each crop's pixel size (from its box "
                        "and K) (default ds, or the --init-from checkpoint's)")
    p.add_argument("--mask-input", choices=("visible", "amodal"), help="silhouette the network sees: the visible "
                   "mask (default) or the amodal mask (the whole object, occluded part included; needs shards with "
                   "amodal_mask, i.e. a clutter dataset, and --inputs ds); eval uses the checkpoint's")
    p.add_argument("--decoder-channels", nargs=5, type=int, metavar="C", help="five decoder widths (default width/4 halving)")
    _train_learning_arguments(p)
    p.add_argument("--pretrained", metavar="imagenet|none|PATH",
                   help="encoder init: 'imagenet' uses torchvision weights only if already in the torch hub cache "
                        "(never downloads; warns and starts random otherwise), a path loads a torchvision ResNet "
                        f"state dict, 'none' is random (default {d.pretrained})")
    p.add_argument("--init-from", metavar="CKPT", help="start from this checkpoint's weights (fine-tuning; fresh optimiser)")
    p.add_argument("--epochs", type=int, help=f"epochs (default {d.epochs}); the run's budget is min(--max-steps, "
                   "epochs x steps per epoch) optimiser steps, and the learning-rate schedule ends at its floor on "
                   "the budget's last step")
    p.add_argument("--lr", type=float, help=f"Adam learning rate (default {d.lr:g})")
    p.add_argument("--batch-size", type=int, help=f"crops per batch (default {d.batch_size})")
    p.add_argument("--weight-decay", type=float, help=f"Adam weight decay (default {d.weight_decay:g})")
    p.add_argument("--steps-per-epoch", type=int, metavar="N", help="cap batches per epoch (quick runs; part of the "
                   "budget)")
    p.add_argument("--max-steps", type=int, metavar="N", help="at most N optimiser steps in total (the budget, with "
                   "--epochs); --resume without --epochs/--max-steps keeps the run's budget")
    p.add_argument("--val-batches", type=int, metavar="N", help="cap validation batches per epoch")
    p.add_argument("--read-block", type=int, metavar="K", help="shuffle blocks of K consecutive samples instead of "
                   "single samples: fewer, larger HDF5 reads (default 1 = fully random)")
    p.add_argument("--workers", dest="num_workers", type=int, metavar="N", help="DataLoader workers (default: 2 "
                   "with a GPU; on the CPU the cores the training threads leave free, often 0)")
    p.add_argument("--seed", type=int, help=f"seed of torch/numpy/random, batch order and workers (default {d.seed})")
    p.add_argument("--device", help="auto (CUDA if available), cpu, cuda, cuda:N (default auto)")
    p.add_argument("--threads", type=int, metavar="N", help="torch CPU threads (default: torch's, one per core; the "
                   "run's first log line states it); on a CPU "
                   "shared with other jobs 1 can be much faster than all cores, whose threads then spin-wait")
    p.add_argument("--no-amp", dest="amp", action="store_const", const=False, help="disable mixed precision on CUDA")
    p.add_argument("--channels-last", dest="channels_last", action="store_const", const=True,
                   help="NHWC tensors (default: on the CPU where oneDNN runs them, where they are faster)")
    p.add_argument("--no-channels-last", dest="channels_last", action="store_const", const=False, help="NCHW tensors")
    p.add_argument("--cpu-bf16", action="store_const", const=True, help="bfloat16 autocast on a CPU with native bf16 "
                   "kernels (AVX-512 BF16, AMX): faster, but moves losses by about 1e-3 relative (default off)")
    p.add_argument("--imagenet-norm", action="store_const", const=True, help="ImageNet-normalise RGB (rgbd input)")
    p.add_argument("--inpaint", dest="inpaint", action="store_const", const=True, help="Telea-inpaint the depth "
                   "holes of training and validation crops, as evaluation and prediction do (default off; on in the "
                   "small-data preset)")
    p.add_argument("--no-inpaint", dest="inpaint", action="store_const", const=False,
                   help="train on the crops' holes as they are (they read as their region's mean depth)")
    p.add_argument("--no-progress", dest="progress", action="store_const", const=False, help="no tqdm bars")
    p.add_argument("--resume", action="store_true", help="continue --out/last.pt (same run, same batches); "
                   "--epochs/--max-steps may be raised")
    p.add_argument("--overwrite", action="store_true", help="start a new run even if --out has one")


def _train_learning_arguments(p: argparse.ArgumentParser) -> None:
    """Flags beyond the paper's setting: preset, decoder, uncertainty head, schedule, early stopping, augmentation."""
    from xsection_toolkit.trainer.train import LR_SCHEDULES, PRESETS

    p.add_argument("--preset", choices=sorted(PRESETS), help="named starting point below --config and flags: 'paper' "
                   "(the defaults: ResNet-50, plain decoder, lr 1e-5, 40 epochs) or 'small-data' (ResNet-18 U-Net, "
                   "batch 32, flips, lr 1e-3 cosine, early stopping, the object head and, with --inputs ds+scale, the pixel "
                   "size as an input, inpainted depth holes: for a few hundred synthetic crops from scratch, of the "
                   "objects it is to see; "
                   "add --object-loss 0 --no-scale-input --no-inpaint for objects unlike its training set)")
    p.add_argument("--decoder", choices=("plain", "unet"), help="plain = the paper's skip-free decoder (default); "
                   "unet = encoder-decoder skip connections")
    p.add_argument("--uncertainty", choices=("laplace", "gaussian"), help="add a per-pixel log-scale head trained with "
                   "the Laplace or Gaussian negative log-likelihood (default: none)")
    p.add_argument("--crop-gain", dest="crop_gain", action="store_const", const=True, help="one learnt gain per "
                   "crop from the code's global average, multiplying the decoder's thickness (off by default)")
    p.add_argument("--no-crop-gain", dest="crop_gain", action="store_const", const=False, help="no per-crop gain")
    p.add_argument("--scale-input", dest="scale_input", action="store_const", const=True, help="with a '+scale' "
                   "layout, give the network the crop's pixel size as an input channel too, so it sees the object's "
                   "metric size (off by default)")
    p.add_argument("--no-scale-input", dest="scale_input", action="store_const", const=False,
                   help="the pixel size only converts the output to metres")
    p.add_argument("--loss", choices=("l2", "l2+log"), help="training loss without an uncertainty head: l2 (the "
                   "paper's, default) or l2+log (L2 over the squared mean thickness plus the squared log error)")
    p.add_argument("--object-loss", type=float, metavar="W", help="weight of an auxiliary head's cross-entropy "
                   "that names each training crop's object, beside the thickness loss (default 0: no head; "
                   "prediction never uses it)")
    p.add_argument("--lr-schedule", choices=LR_SCHEDULES, help="learning-rate schedule (default constant)")
    p.add_argument("--warmup-steps", type=int, metavar="N", help="linear learning-rate warm-up steps (default 0)")
    p.add_argument("--early-stopping", type=int, metavar="E", help="stop after E epochs without a better val loss")
    p.add_argument("--augment", action="store_const", const=True, help="training augmentation (flip, box jitter, "
                   "depth noise and holes, silhouette erosion/dilation, colour jitter)")
    p.add_argument("--no-augment", dest="augment", action="store_const", const=False, help="no augmentation")


def train_config_from_args(args: argparse.Namespace):
    """Merge dataclass defaults < ``--preset`` < ``--config`` file < explicit flags into a :class:`TrainConfig`."""
    from xsection_toolkit.trainer.train import PRESETS, TrainConfig, load_config_file

    values = load_config_file(args.config) if getattr(args, "config", None) else {}
    preset = getattr(args, "preset", None) or values.pop("preset", None)
    values.pop("preset", None)
    if preset is not None:
        if preset not in PRESETS:
            raise SystemExit(f"xsection train: unknown preset {preset!r}; known: {sorted(PRESETS)}")
        values = {**PRESETS[preset], **values}
    for f in dataclasses.fields(TrainConfig):
        v = getattr(args, f.name, None)
        if v is not None:
            values[f.name] = v
    return TrainConfig.from_dict(values)


def _keep_stored_budget(config, args: argparse.Namespace):
    """``--resume`` continues the stored run's budget (``epochs``, ``max_steps``) unless a flag or the config file
    names a new one: the defaults would otherwise silently re-lay its learning-rate schedule."""
    from xsection_toolkit.trainer import checkpoint as ckpt_io

    last = Path(config.out) / "last.pt"
    if not last.is_file():
        return config  # train() says what is missing
    given = set(_config_file_keys(args))
    stored = ckpt_io.load(last)["config"]
    keep = {k: stored[k] for k in ("epochs", "max_steps") if getattr(args, k, None) is None and k not in given}
    return dataclasses.replace(config, **keep)


def _config_file_keys(args: argparse.Namespace) -> list[str]:
    """The fields ``--config`` (and ``--preset``) set, if any."""
    from xsection_toolkit.trainer.train import PRESETS, load_config_file

    values = load_config_file(args.config) if getattr(args, "config", None) else {}
    preset = getattr(args, "preset", None) or values.get("preset")
    return [*values, *PRESETS.get(preset, {})] if preset else list(values)


def train_run(args: argparse.Namespace) -> int:
    """``xsection train``."""
    from xsection_toolkit.trainer.train import train

    config = train_config_from_args(args)
    if not config.data and not args.resume:
        raise SystemExit("xsection train: give --data DIR (or 'data' in --config)")
    if args.resume:
        config = _keep_stored_budget(config, args)
    summary = train(config, resume=args.resume, overwrite=args.overwrite)
    print(json.dumps({k: v for k, v in summary.items() if k != "val"}, indent=2, default=str))
    return 0


# -- eval -----------------------------------------------------------------------------------------------------
def evaluate_add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``xsection eval``."""
    p.description = ("2-D evaluation of a checkpoint in the layout of the paper's Table 1 (absolute / squared "
                     "relative difference, RMSE linear and log, pooled over all object pixels with GT > 0) against "
                     "the mean-thickness baseline. Prints the table and writes JSON and a PNG sample grid.")
    p.add_argument("--checkpoint", required=True, metavar="CKPT", help="trainer checkpoint (best.pt or last.pt)")
    p.add_argument("--data", required=True, nargs="+", metavar="DIR", help="dataset folder(s) to evaluate")
    p.add_argument("--split", default="held-out", choices=("held-out", "train", "val", "test_objects"),
                   help="split to evaluate: held-out (default) = the held-out views (val) and, where the dataset has "
                        "them, the held-out objects (test_objects), one table each")
    p.add_argument("--no-inpaint", dest="inpaint", action="store_false",
                   help="do not Telea-inpaint depth holes first (inpainting is the paper's test-time step)")
    p.add_argument("--baseline", type=float, metavar="M", help="baseline thickness in metres (default: the train-split "
                   "object mean stored in the checkpoint)")
    p.add_argument("--baseline-data", nargs="+", metavar="DIR", help="compute the baseline from these folders' train split")
    p.add_argument("--batch-size", type=_positive_int, default=50, help="crops per batch (default 50)")
    p.add_argument("--workers", type=int, default=2, help="DataLoader workers (default 2)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:N (default auto)")
    p.add_argument("--max-batches", type=int, metavar="N", help="evaluate only the first N batches")
    p.add_argument("--out-json", metavar="FILE", help="result JSON (default CKPT_DIR/eval-<split>.json)")
    p.add_argument("--out-png", metavar="FILE", help="sample grid PNG (default CKPT_DIR/eval-<split>.png)")
    p.add_argument("--samples", type=int, default=6, help="rows in the sample grid (default 6; 0 = no PNG)")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no tqdm bars")


def evaluate_run(args: argparse.Namespace) -> int:
    """``xsection eval``."""
    from xsection_toolkit.trainer.evaluate import evaluate_checkpoint, present_splits

    base = Path(args.checkpoint).parent
    splits = present_splits(args.data) if args.split == "held-out" else [args.split]
    if not splits:
        raise SystemExit(f"xsection eval: {args.data}: no held-out samples (no 'val' or 'test_objects' split)")
    if len(splits) > 1 and (args.out_json or args.out_png):
        raise SystemExit("xsection eval: --out-json/--out-png name one file; with several splits give --split")
    for split in splits:
        out_json = args.out_json or base / f"eval-{split}.json"
        out_png = None if args.samples == 0 else (args.out_png or base / f"eval-{split}.png")
        res = evaluate_checkpoint(args.checkpoint, args.data, split=split, inpaint=args.inpaint,
                                  batch_size=args.batch_size, num_workers=args.workers, device=args.device,
                                  baseline=args.baseline, baseline_data=args.baseline_data, out_json=out_json,
                                  out_png=out_png, num_samples=args.samples, max_batches=args.max_batches,
                                  progress=args.progress)
        print(res["table"])
        print(f"wrote {out_json}" + (f" and {out_png}" if out_png else ""))
    return 0


# -- predict --------------------------------------------------------------------------------------------------
def prediction_image(rgb, thickness):
    """(H, W', 3) uint8: the frame's RGB (if any) beside the predicted thickness (H, W) float32 m, colour-mapped
    from 0 with a colour bar in mm."""
    import numpy as np

    from xsection_toolkit.dataset_spec import preview

    top = max(float(np.max(thickness)), 1e-3)
    tile = preview.with_colorbar(preview.label(preview.colorize(thickness, 0.0, top), f"thickness 0-{1000 * top:.0f} mm"),
                                 0.0, top)
    return preview.hstack([np.asarray(rgb, np.uint8)[..., :3], tile]) if rgb is not None else tile


def predict_add_arguments(p: argparse.ArgumentParser) -> None:
    """Arguments of ``xsection predict``."""
    p.description = ("Predict full-frame thickness maps. Each input frame is an .npz in the render-scene output format "
                     "(rgb (H,W,3) uint8, depth (H,W) float32 m, instance (H,W) int with 0 = background, K (3,3)); "
                     "every instance is cropped to a 4:3 box, predicted and pasted back inside its mask (nearer "
                     "objects win overlaps). Writes OUT/<frame>.npz with thickness (H,W) float32 m, instance "
                     "(H,W) int32 (the id whose prediction each pixel holds), ids, boxes and K, and thickness_sigma (H,W) "
                     "float32 m for a model trained with --uncertainty.")
    p.add_argument("--checkpoint", required=True, metavar="CKPT", help="trainer checkpoint")
    p.add_argument("--frames", required=True, nargs="+", metavar="PATH", help="frame .npz files and/or folders of them")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--ids", nargs="+", type=int, metavar="ID", help="only these instance ids (default all)")
    p.add_argument("--margin", type=float, metavar="F", help="crop box growth factor (default: the training data's, "
                   "stored in the checkpoint; 1.0 if absent)")
    p.add_argument("--min-pixels", type=int, default=20, help="skip instances smaller than this (default 20)")
    p.add_argument("--no-inpaint", dest="inpaint", action="store_false", help="do not Telea-inpaint depth holes first")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:N (default auto)")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no tqdm bar")


def _frame_files(paths) -> list[Path]:
    files = []
    for p in map(Path, paths):
        if p.is_dir():
            files.extend(sorted(p.glob("*.npz")))
        elif p.is_file():
            files.append(p)
        else:
            raise SystemExit(f"xsection predict: {p}: no such file or folder")
    if not files:
        raise SystemExit(f"xsection predict: no .npz frames in {list(map(str, paths))}")
    return files


def predict_run(args: argparse.Namespace) -> int:
    """``xsection predict``."""
    from tqdm import tqdm

    from xsection_toolkit.dataset_spec.preview import write_png
    from xsection_toolkit.trainer.checkpoint import load_model
    from xsection_toolkit.trainer.predict import (
        amodal_masks_from_frame,
        load_frame,
        masks_from_instance,
        predict_frame,
        save_prediction,
    )
    from xsection_toolkit.trainer.train import pick_device

    device = pick_device(args.device)
    model, ckpt = load_model(args.checkpoint, device)
    norm = bool(ckpt["config"].get("imagenet_norm", False))
    margin = args.margin if args.margin is not None else float(ckpt.get("crop_margin", 1.0))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    files = _frame_files(args.frames)
    for f in tqdm(files, desc="predict", disable=not args.progress):
        frame = load_frame(f)
        pred = predict_frame(model, frame.get("rgb"), frame["depth"], masks_from_instance(frame["instance"], args.ids),
                             inpaint=args.inpaint, min_pixels=args.min_pixels, device=device, imagenet_norm=norm,
                             margin=margin, amodal_masks=amodal_masks_from_frame(frame, args.ids), K=frame.get("K"))
        save_prediction(out / f"{f.stem}.npz", pred, frame.get("K"))
        write_png(out / f"{f.stem}.png", prediction_image(frame.get("rgb"), pred.thickness))
    print(f"wrote {len(files)} thickness map(s) and PNG(s) to {out}")
    return 0


COMMANDS = {
    "train": ("train the X-Section network on shard datasets", train_add_arguments, train_run),
    "eval": ("2-D metrics of a checkpoint (paper Table 1 layout)", evaluate_add_arguments, evaluate_run),
    "predict": ("full-frame thickness maps from RGB-D frames + instance masks", predict_add_arguments, predict_run),
}


def main(argv=None) -> int:
    """Stand-alone entry (``python -m xsection_toolkit.trainer.cli train ...``) until the main CLI wires these in."""
    parser = argparse.ArgumentParser(prog="xsection-trainer")
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (help_text, add, run) in COMMANDS.items():
        sp = sub.add_parser(name, help=help_text)
        add(sp)
        sp.set_defaults(_run=run)
    args = parser.parse_args(argv)
    return args._run(args)


if __name__ == "__main__":
    sys.exit(main())
