"""Synthetic pipeline throughput: crops/s of configs/default.yaml with crop-region rendering against rendering
the full frame and cropping afterwards (same outputs), and the share of time in each stage."""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402

from xsection_toolkit.dataset_spec.config import load_config  # noqa: E402
from xsection_toolkit.pipelines import synthetic  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def measure(region: str, views: int) -> dict:
    config = load_config(ROOT / "configs" / "default.yaml",
                         {"views_per_object": views, "samples_per_shard": 1000, "render": {"region": region}})
    with tempfile.TemporaryDirectory() as tmp:
        return synthetic.run(config, Path(tmp) / "ds", progress=False)


def shares(report: dict) -> str:
    t = {k: v for k, v in report["stats"].items() if k not in ("samples", "items", "skipped_shards")}
    busy = sum(t.values())
    return ", ".join(f"{k} {100 * v / busy:.0f}%" for k, v in sorted(t.items(), key=lambda kv: -kv[1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--views", type=int, default=3, help="views per object for the crop-region run (11 objects)")
    ap.add_argument("--full-views", type=int, default=1, help="views per object for the full-frame run")
    args = ap.parse_args()
    crop = measure("crop", args.views)
    full = measure("full", args.full_views)
    rows = ["| rendering | crops | wall (s) | crops/s | time per stage |", "|---|---|---|---|---|",
            f"| crop region (default) | {crop['samples_rendered']} | {crop['wall_s']:.1f} | {crop['crops_per_s']:.2f} | {shares(crop)} |",
            f"| full frame, then crop | {full['samples_rendered']} | {full['wall_s']:.1f} | {full['crops_per_s']:.2f} | {shares(full)} |",
            "", f"Crop-region rendering: **{crop['crops_per_s'] / full['crops_per_s']:.1f}x** the throughput of the "
                f"full-frame way (640x480, NYU intrinsics, 16 spp RGB + OIDN denoise, 1-spp data pass, 128x96 crops; "
                f"wall time includes Blender start-up and writing shards)."]
    write_result("dataset", "Synthetic pipeline (configs/default.yaml)", rows)


if __name__ == "__main__":
    main()
