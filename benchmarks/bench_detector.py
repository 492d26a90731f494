"""``xsection train-detector`` at small scale: Mask R-CNN (maskrcnn_resnet50_fpn_v2) trained class-agnostic on BOP
scenes that ``xsection scenes`` rendered, held-out mask AP (COCO segm). Renders the scenes first unless
``--scenes`` names a folder that holds them.

    python benchmarks/bench_detector.py --scenes /tmp/det_scenes --max-steps 30 --image-size 160
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402

from xsection_toolkit.trainer.detector import DetectorTrainConfig, train_detector  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", required=True, help="folder of xsection scenes (rendered there when it is missing)")
    ap.add_argument("--config", default="configs/scenes.yaml", help="scenes config for the render (when needed)")
    ap.add_argument("--out", default="/tmp/bench-detector/detector.pt")
    ap.add_argument("--max-steps", type=int, default=30)
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--image-size", type=int, default=160)
    ap.add_argument("--init-from", help="weights to start from (default: random initialisation)")
    args = ap.parse_args()
    scenes = Path(args.scenes)
    if not scenes.exists():
        subprocess.run([str(Path(sys.executable).parent / "xsection"), "scenes", "--config", args.config, "--out",
                        str(scenes)], check=True)
    config = DetectorTrainConfig(max_steps=args.max_steps, batch_size=args.batch_size, image_size=args.image_size)
    report = train_detector([scenes], Path(args.out), config, Path(args.init_from) if args.init_from else None)
    m = report["metrics"]
    manifest = json.loads((scenes / "manifest.json").read_text()) if (scenes / "manifest.json").is_file() else {}
    size = manifest.get("image") or manifest.get("config", {}).get("image", "?")
    rows = [
        "| scenes (train / held out) | images (train / held out) | held-out instances | init | steps x batch | "
        "image side | train s | s/step | held-out mask AP | AP50 | AP75 | mean loss, first -> last steps |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        f"| {len(report['train_scenes'])} / {len(report['held_out_scenes'])} | {report['train_images']} / "
        f"{report['held_out_images']} | {m['instances']} | {report['init_from'] or 'random'} | "
        f"{report['steps']} x {args.batch_size} | {args.image_size} px | {report['train_s']:.0f} | "
        f"{report['train_s'] / report['steps']:.1f} | {m['AP']:.3f} | {m['AP50']:.3f} | {m['AP75']:.3f} | "
        f"{report['loss_start']:.2f} -> {report['loss_end']:.2f} ({report['loss_window']} steps each) |",
        "",
        f"Scenes: {scenes} (render settings: {size}); evaluation {report['eval_s']:.0f} s.",
    ]
    write_result("detector", "Mask R-CNN fine-tuning (xsection train-detector), held-out mask AP", rows)


if __name__ == "__main__":
    main()
