"""YCB-Video rebuild-and-render speed at 640x480: frames/s for reading a frame, posing its models and
rendering depth, instance ids and thickness, on a fixture in the real layout (3 objects per frame)."""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import write_result  # noqa: E402

from xsection_toolkit.blender_addon.renderer import BlenderRenderer  # noqa: E402
from xsection_toolkit.pipelines import ycbv_pipeline  # noqa: E402
from xsection_toolkit.pipelines.ycbv_fixture import write_fixture  # noqa: E402
from xsection_toolkit.pipelines.ycbv_pipeline import YCBVConfig, blender_depth_fn  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames-per-video", type=int, default=10)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp, BlenderRenderer() as renderer:
        root = Path(tmp) / "ycbv"
        write_fixture(root, videos=(1, 60), frames_per_video=args.frames_per_video,
                      depth_fn=blender_depth_fn(renderer))
        config = YCBVConfig(frames_per_video=args.frames_per_video, frames_per_shard=10)
        report = ycbv_pipeline.run(root, config, Path(tmp) / "out", progress=False, renderer=renderer)
    frames_per_s = report["items_rendered"] / report["stats"]["render_frames"]
    rows = [f"{report['items_rendered']} frames (640x480, 3 objects each, data pass only: depth, instance, "
            f"thickness) -> {report['num_samples']} crops: **{frames_per_s:.2f} frames/s** for "
            f"read + rebuild + render + align + crop; {report['wall_s']:.1f} s wall including shard writing."]
    write_result("ycbv", "YCB-Video rebuild and render", rows)


if __name__ == "__main__":
    main()
