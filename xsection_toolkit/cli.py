"""The ``xsection`` command. Subcommands import their machinery lazily so ``--help`` stays fast."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def write_render(out: Path, arrays: dict) -> None:
    """Write ``render-scene``'s arrays to ``out`` (``.npz`` or ``.h5``) under a temporary name with this process's
    id, then rename it: runs writing the same ``--out`` at once each leave a whole file, the last one wins."""
    import numpy as np

    from xsection_toolkit.dataset_spec.files import atomic_write

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(out, keep_suffix=True) as tmp:  # savez appends ".npz" to a name without it
        if out.suffix == ".npz":
            np.savez_compressed(tmp, **arrays)
        else:
            import h5py

            with h5py.File(tmp, "w") as h5:
                for k, v in arrays.items():
                    v = np.asarray(v)
                    h5.create_dataset(k, data=v, compression="lzf" if v.ndim >= 2 and v.size > 64 else None)


def _render_scene(args) -> int:
    import numpy as np

    from xsection_toolkit.blender_addon.renderer import BlenderRenderer
    from xsection_toolkit.dataset_spec.preview import render_previews
    from xsection_toolkit.dataset_spec.scene import SceneError, load_scene

    out = Path(args.out)
    if out.suffix not in (".npz", ".h5"):
        raise SystemExit(f"--out {out}: use a .npz or .h5 file name")
    scene = load_scene(args.scene)
    if args.samples is not None:  # 0 is a value to refuse, not "unset"
        if args.samples < 1:
            raise SceneError(f"--samples {args.samples}: must be at least 1")
        scene.render.samples = args.samples
    if args.layers is not None:
        if args.layers < 1:
            raise SceneError(f"--layers {args.layers}: must be at least 1")
        scene.render.layers = args.layers
    from xsection_toolkit.pipelines.interrupts import deferred

    # Cycles swallows a signal that arrives inside its render; deferred() raises it once the render is back.
    with deferred(), BlenderRenderer(threads=args.threads) as renderer:
        result = renderer.render(scene, passes=tuple(args.passes) if args.passes else None)
    arrays = result.full_frame() if args.full_frame else result.arrays()
    extra = {"K": scene.camera.K, "world_from_camera": np.asarray(scene.world_from_camera),
             "crop": np.array(result.crop if not args.full_frame else (0, 0, *result.full_size))}
    write_render(out, {**arrays, **extra})
    for w in result.warnings:
        print(f"warning: {w}", file=sys.stderr)
    print(f"wrote {out} ({', '.join(sorted(arrays))}) in {result.stats['total_s']:.2f} s")
    if args.previews:
        for p in render_previews(arrays, Path(args.previews) / out.stem):
            print(f"wrote {p}")
    return 0


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The argument parser; with ``only``, the lazily imported subcommands other than ``only`` are stubs."""
    parser = argparse.ArgumentParser(
        prog="xsection",
        description="Render RGB-D + cross-sectional thickness datasets with Blender, train the X-Section "
                    "network on them and fuse thickness into TSDF volumes.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("render-scene", help="render one scene JSON to arrays (rgb, depth, instance, thickness, "
                                            "amodal, layers)",
                       description="Render a scene description (dataset_spec/scene.schema.json) with Cycles on "
                                   "the CPU and write its arrays: rgb (H,W,3) uint8 straight alpha, alpha, "
                                   "depth (H,W) float32 m planar z, instance (H,W) int32, thickness (H,W) "
                                   "float32 m, plus K, world_from_camera and the rendered crop box. When asked "
                                   "for (--passes, or render.passes / render.layers > 1 in the scene): amodal "
                                   "(N_objects,H,W) uint8, 1 inside object i's silhouette as if no other object "
                                   "were there, in scene order; layers (H,W,L,2) float32 m planar z, the first L "
                                   "solid intervals (z_entry, z_exit) along each pixel ray across all objects, "
                                   "0 where none.")
    p.add_argument("scene", help="scene JSON file; relative mesh paths resolve against its folder")
    p.add_argument("--out", required=True, help="output .npz or .h5 file (written atomically)")
    p.add_argument("--previews", metavar="DIR", help="also write PNG previews (RGB, depth, thickness, instances)")
    p.add_argument("--passes", nargs="+", choices=["rgb", "depth", "instance", "thickness", "amodal", "layers"],
                   help="passes to render (default: the scene's render.passes, or rgb depth instance thickness)")
    p.add_argument("--layers", type=int, metavar="L",
                   help="override render.layers: solid intervals per pixel in 'layers' (L > 1 renders it)")
    p.add_argument("--samples", type=int, help="override render.samples of the RGB pass")
    p.add_argument("--full-frame", action="store_true", help="paste a cropped render into full-frame arrays")
    p.add_argument("--threads", type=int, help="Cycles CPU threads (default: all cores)")
    p.set_defaults(func=_render_scene)

    for name, (target, help_text) in COMMANDS.items():
        if only is None or name == only:
            _add_lazy(sub, name, target, help_text)
        else:
            sub.add_parser(name, help=help_text, add_help=False)
    return parser


# name -> (module[:prefix] defining <prefix>_add_arguments / <prefix>_run, one-line help). Only the module of the
# command being run is imported, so `xsection validate` does not pay for importing torch.
COMMANDS = {
    "dataset": ("xsection_toolkit.pipelines.synthetic:cli", "render a synthetic dataset (random views, NYU/procedural backgrounds, 4:3 crops, HDF5 shards)"),
    "dataset-ycbv": ("xsection_toolkit.pipelines.ycbv_pipeline:cli", "render thickness aligned with YCB-Video frames into shards"),
    "validate": ("xsection_toolkit.pipelines.validate:cli", "check every shard of a dataset folder against the spec"),
    "preview": ("xsection_toolkit.pipelines.dataset_preview:cli", "write a contact sheet and statistics of a dataset"),
    "export": ("xsection_toolkit.pipelines.export:cli", "write a dataset as WebDataset tar shards (.npy per field, .json metadata) for other loaders"),
    "view": ("xsection_toolkit.pipelines.view:cli", "write a PNG per sample (RGB, depth, mask, thickness, ...) with colour bars in mm"),
    "scenes": ("xsection_toolkit.pipelines.scenes:cli", "render full-frame multi-object scenes on a support plane in the BOP layout (rgb, depth, masks, COCO, thickness)"),
    "tabletop": ("xsection_toolkit.pipelines.tabletop:cli", "render a tabletop sequence (objects on a table, camera orbit, ground truth per frame)"),
    "train": ("xsection_toolkit.cli:train", "train the X-Section network on shards"),
    "eval": ("xsection_toolkit.trainer.cli:evaluate", "2-D evaluation (the paper's Table 1) of a checkpoint"),
    "train-detector": ("xsection_toolkit.trainer.detector:train_detector", "fine-tune Mask R-CNN class-agnostic on BOP scene renders (xsection scenes) and report held-out mask AP"),
    "predict": ("xsection_toolkit.trainer.cli:predict", "predict full-frame thickness maps from frames and instance masks"),
    "fuse": ("xsection_toolkit.experiments.fusion_eval:fuse", "fuse a tabletop sequence or YCB-Video videos with DF, GT and predicted thickness; the paper's Table 3 and Figure 8"),
    "reconstruct": ("xsection_toolkit.experiments.reconstruct:reconstruct", "reconstruct a recording's objects (TUM RGB-D, BOP scene, YCB-Video video, Voxlets scene or a tabletop sequence) with thickness fusion: mesh, volume, report"),
    "eval-voxlets": ("xsection_toolkit.experiments.eval_voxlets:eval_voxlets", "the paper's Table 4 on Voxlets tabletop scenes: DF and thickness fusion per scene and in total, with the published figures"),
    "demo": ("xsection_toolkit.experiments.demo", "the whole loop on the embedded default: dataset, training, tabletop sequence, fusion report"),
}


def train_add_arguments(p: argparse.ArgumentParser) -> None:
    """``xsection train``: the trainer's flags, and the validation of its datasets that runs first."""
    from xsection_toolkit.trainer.cli import train_add_arguments as add

    add(p)
    p.add_argument("--no-validate", action="store_true", help="skip `xsection validate` of the --data and "
                   "--val-data folders before training (it reads every shard once, checksums included)")


def train_run(args: argparse.Namespace) -> int:
    """``xsection train``, refused on a dataset that ``xsection validate`` rejects (the trainer, a layer below the
    pipelines, cannot run the validator itself)."""
    from xsection_toolkit.dataset_spec.webdataset import is_webdataset
    from xsection_toolkit.pipelines.validate import validate_dataset
    from xsection_toolkit.trainer.cli import train_config_from_args
    from xsection_toolkit.trainer.cli import train_run as run

    if not args.no_validate:
        config = train_config_from_args(args)
        roots = dict.fromkeys(str(r) for r in [*(config.data or []), *(config.val_data or [])])
        for root in roots:
            if is_webdataset(Path(root)):
                continue  # an export: its tars carry no shard checksums to verify
            report = validate_dataset(Path(root))
            if not report.ok:
                for problem in report.problems[:10]:
                    print(f"problem: {problem}", file=sys.stderr)
                print(f"error: xsection train: {root}: the dataset fails validation ({len(report.problems)} "
                      f"problems); nothing was trained (`xsection validate {root}` lists them all; --no-validate "
                      f"trains anyway)", file=sys.stderr)
                return 2
    return run(args)


def _add_lazy(sub, name: str, target: str, help_text: str) -> None:
    """Register a subcommand whose module defines ``[prefix_]add_arguments(parser)`` and ``[prefix_]run(args)``."""
    import importlib

    module_name, _, prefix = target.partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        missing = (exc.name or "").split(".")[0]
        if missing in ("torch", "torchvision", "open3d"):
            raise SystemExit(f"xsection {name}: needs {missing}; install the extra: pip install -e '.[train]'") from exc
        raise
    add = getattr(module, f"{prefix}_add_arguments" if prefix else "add_arguments")
    run = getattr(module, f"{prefix}_run" if prefix else "run")
    p = sub.add_parser(name, help=help_text, description=(module.__doc__ or help_text).strip().split("\n\n")[0])
    add(p)
    p.set_defaults(func=run)


def main(argv: list[str] | None = None) -> int:
    """Run the ``xsection`` command with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    from xsection_toolkit.pipelines import interrupts

    # SIGINT and SIGTERM end every command with a message and 128 + the signal, never a traceback
    # (pipelines/interrupts.py; the shard engine defers them to safe points while Blender renders).
    argv = sys.argv[1:] if argv is None else argv
    command = next((a for a in argv if not a.startswith("-")), None)
    try:
        with interrupts.installed():
            return _run_command(argv, command)
    except KeyboardInterrupt as exc:
        stopped = exc if isinstance(exc, interrupts.Interrupted) else interrupts.Interrupted(2)
        print(f"\nxsection {command or ''}: {stopped}".rstrip(), file=sys.stderr)
        return stopped.status


def _run_command(argv: list[str], command: str | None) -> int:
    args = build_parser(only=command if command in COMMANDS else "").parse_args(argv)
    from xsection_toolkit.dataset_spec.scene import SceneError
    from xsection_toolkit.dataset_spec.shards import SpecError

    try:
        return int(args.func(args) or 0)
    except (SceneError, SpecError, FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # the environment (a full disk, no permission): strerror and the path, no traceback
        print(f"error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
