"""YCB-Video-aligned shards: real RGB, depth and label crops paired with thickness rendered from the poses.

For every selected frame the scene is rebuilt in Blender from the meta file (models at ``poses``, the meta's
own intrinsics, the camera frame as world), and depth, instance ids and thickness are rendered at 640x480.
Each annotated object then becomes one crop: its 4:3 box from the **label** mask, real RGB and real depth
(holes kept as 0 for test-time inpainting), silhouette = ``label == class``, and the rendered thickness of
that object. Per object an alignment check compares the rendered model depth with the real depth where the label
agrees; its median and 90th percentile are stored with the object's crop and can filter bad poses.

The paper used 100 frames of each of the 80 training videos; videos 0048-0059 are the validation split.
"""

from __future__ import annotations

import functools
import json
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.dataset_spec.scene import ObjectSpec, RenderSettings, Scene
from xsection_toolkit.dataset_spec.camera import PinholeCamera

from xsection_toolkit.dataset_spec import crop

from . import engine
from .ycbv import YCBVideo, YCBVideoError, is_validation_video

#: ``sample_index`` of a crop = frame number in the dataset * this + the crop's position in its frame.
MAX_OBJECTS_PER_FRAME = 100
SPLIT_CODE = {name: i for i, name in enumerate(spec.SPLITS)}


@dataclass
class YCBVConfig:
    frames_per_video: int = 100  # the paper: 100 frames of each training video
    videos: list | None = None  # default: every video found
    frame_mode: str = "even"  # or "image_set"
    image_set: str | None = None
    frames_per_shard: int = 20
    min_visible_px: int = 200
    max_align_median_m: float | None = None  # drop object crops whose alignment median exceeds this
    crop_width: int = 128
    crop_height: int = 96
    crop_margin: float = 1.0


def alignment(rendered_depth: np.ndarray, rendered_instance: np.ndarray, instance_id: int, class_index: int,
              real_depth: np.ndarray, label: np.ndarray) -> tuple[float, float, int]:
    """(median, p90) of |rendered - real| depth in metres over one object's pixels where both depths are
    valid and the label shows the object's class, and the number of such pixels (NaNs if none)."""
    agree = (rendered_instance == instance_id) & (label == class_index) & (real_depth > 0) & (rendered_depth > 0)
    if not agree.any():
        return float("nan"), float("nan"), 0
    diff = np.abs(rendered_depth[agree] - real_depth[agree])
    return float(np.median(diff)), float(np.percentile(diff, 90)), int(agree.sum())


class YCBVPipeline:
    def __init__(self, root: Path, config: YCBVConfig):
        self.data = YCBVideo(root)
        self.config = config
        videos = config.videos or self.data.sequences()
        missing = sorted(set(videos) - set(self.data.sequences()))
        if missing:
            raise YCBVideoError(f"{root}/data: videos {missing} not found")
        self.frames = [(seq, f) for seq in sorted(videos)
                       for f in self.data.select_frames(seq, config.frames_per_video, mode=config.frame_mode,
                                                        image_set=config.image_set)]
        self.config_hash = spec.config_hash({"root": str(Path(root).resolve()), **asdict(config)})

    @property
    def num_shards(self) -> int:
        return (len(self.frames) + self.config.frames_per_shard - 1) // self.config.frames_per_shard

    # -- the engine's job protocol (pipelines.engine.ShardJob) ---------------------------------------

    source = "real"
    threads = None
    device = "auto"

    @property
    def crop_size(self) -> tuple[int, int]:
        return self.config.crop_width, self.config.crop_height

    def shard_items(self, shard: int) -> list[tuple[int, int, int]]:
        """``(frame number in the dataset, video, frame id)`` of the frames of a shard."""
        per = self.config.frames_per_shard
        return [(i, *self.frames[i]) for i in range(shard * per, min((shard + 1) * per, len(self.frames)))]

    def render_item(self, renderer, item: tuple[int, int, int], stats: dict) -> list[dict]:
        t = time.perf_counter()
        samples = self.render_frame(renderer, item[1], item[2], stats)
        for j, s in enumerate(samples):
            s["sample_index"] = item[0] * MAX_OBJECTS_PER_FRAME + j
        stats["render_frames"] += time.perf_counter() - t
        return samples

    def shard_attrs(self, shard: int) -> dict:
        return {"object_names": json.dumps(self.data.classes)}

    def manifest_extras(self, out: Path, entries: list[dict]) -> dict:
        import h5py

        align = []
        for e in entries:
            with h5py.File(Path(out) / spec.SHARD_DIR / e["file"], "r") as h5:
                align.extend(h5["align_median_m"][()].tolist())
        a = np.array([v for v in align if np.isfinite(v)])
        return {"name": "ycb-video-aligned", "config": asdict(self.config), "root": str(self.data.root),
                "object_names": self.data.classes,
                "alignment_median_m": {"median": float(np.median(a)) if a.size else None,
                                       "p90": float(np.percentile(a, 90)) if a.size else None,
                                       "max": float(a.max()) if a.size else None}}

    def render_frame(self, renderer, seq: int, frame_id: int, stats: dict) -> list[dict]:
        """All crops of one frame (objects under ``min_visible_px`` skipped and counted)."""
        c = self.config
        frame = self.data.read_frame(seq, frame_id)
        h, w = frame.label.shape
        objects = [ObjectSpec(self.data.model_path(o.class_name), o.camera_from_object, o.class_name)
                   for o in frame.objects]
        for o in objects:
            if not Path(o.mesh).is_file():
                raise YCBVideoError(f"{o.mesh}: model of class '{o.name}' (seq {seq:04d} frame {frame_id:06d}) not found")
        scene = Scene(PinholeCamera(frame.K, w, h), np.eye(4), objects, [],
                      RenderSettings(samples=1, denoise=False, passes=("depth", "instance", "thickness")),
                      source=f"{self.data.frame_path(seq, frame_id, 'meta.mat')}")
        result = renderer.render(scene)
        stats["frames"] += 1
        samples = []
        for i, obj in enumerate(frame.objects):
            silhouette = frame.label == obj.class_index
            if silhouette.sum() < c.min_visible_px:
                stats["objects_skipped_small"] += 1
                continue
            med, p90, n_px = alignment(result.depth, result.instance, i + 1, obj.class_index, frame.depth_m, frame.label)
            if c.max_align_median_m is not None and not (med <= c.max_align_median_m):
                stats["objects_rejected_alignment"] += 1
                continue
            box = crop.crop_box_4x3(silhouette, c.crop_margin)
            size = (c.crop_width, c.crop_height)
            own_thickness = np.where(result.instance == i + 1, result.thickness, 0.0).astype(np.float32)
            samples.append({
                "rgb": crop.crop_and_resize(frame.rgb, box, size, "linear"),
                "depth": crop.crop_and_resize(frame.depth_m, box, size, "depth"),
                "mask": crop.crop_and_resize(silhouette, box, size, "mask"),
                "thickness": crop.crop_and_resize(own_thickness, box, size, "linear"),
                "object_id": obj.class_index - 1, "crop_box": np.array(box), "K": frame.K,
                "image_size": np.array([w, h]), "world_from_camera": frame.world_from_camera,
                "world_from_object": frame.world_from_object(i), "background_id": -1, "seed": 0,
                "sample_index": -1, "split": SPLIT_CODE["val" if is_validation_video(seq) else "train"],
                "visible_px": int(silhouette.sum()), "sequence": seq, "frame": frame_id,
                "align_median_m": np.float32(med), "align_p90_m": np.float32(p90),
                "params": {"class_name": obj.class_name, "align_pixels": n_px,
                           "holes_px": int((frame.depth_m[silhouette] == 0).sum()),
                           "rendered_px": int((result.instance == i + 1).sum())},
            })
            stats["crops"] += 1
        return samples

def job(root: Path, config: YCBVConfig) -> functools.partial:
    """The engine's picklable factory of the YCB-Video-aligned dataset."""
    return functools.partial(YCBVPipeline, Path(root), config)


def run(root: Path, config: YCBVConfig, out: Path, shards: list[int] | None = None, workers: int = 1,
        progress: bool = True, renderer=None) -> dict:
    """Render (the listed or all) shards into ``out`` and write the manifest; returns the engine's report."""
    return engine.run(job(root, config), out, shards, workers, progress, renderer)


def blender_depth_fn(renderer):
    """A ``depth_fn`` for :func:`xsection_toolkit.pipelines.ycbv_fixture.write_fixture` that renders with
    ``renderer`` (an open :class:`~xsection_toolkit.blender_addon.renderer.BlenderRenderer`)."""
    return functools.partial(_render_fixture_depth, renderer)


def _render_fixture_depth(renderer, meshes_in_camera_frame, class_indexes, K, width, height):
    with tempfile.TemporaryDirectory(prefix="xsection-fixture-") as tmp:
        objects = []
        for i, mesh in enumerate(meshes_in_camera_frame):
            path = Path(tmp) / f"m{i}.ply"
            mesh.export(path)
            objects.append(ObjectSpec(path, np.eye(4), f"m{i}"))
        scene = Scene(PinholeCamera(np.asarray(K), width, height), np.eye(4), objects, [],
                      RenderSettings(samples=1, denoise=False, passes=("depth", "instance")), source="fixture")
        result = renderer.render(scene)
    lut = np.array([0] + list(class_indexes), dtype=np.uint8)
    return result.depth, lut[result.instance]


def cli_add_arguments(p) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--root", help="YCB-Video root (data/, models/, image_sets/, classes.txt)")
    src.add_argument("--fixture", metavar="DIR", help="write a small fixture in the real layout to DIR and use it")
    p.add_argument("--frames-per-video", type=int, default=100, help="frames per video, evenly spread (default 100, as the paper)")
    p.add_argument("--videos", type=int, nargs="+", help="video numbers (default: all found)")
    p.add_argument("--image-set", help="take frames from image_sets/NAME.txt instead of spreading them evenly")
    p.add_argument("--frames-per-shard", type=int, default=20)
    p.add_argument("--min-visible-px", type=int, default=200, help="skip objects with fewer label pixels")
    p.add_argument("--max-align-median-mm", type=float, help="drop object crops whose rendered-vs-real depth median exceeds this")
    engine.add_run_arguments(p)


def cli_run(args) -> int:
    root = args.root
    if args.fixture:
        from xsection_toolkit.blender_addon.renderer import BlenderRenderer

        from .ycbv_fixture import write_fixture

        with BlenderRenderer() as renderer:
            info = write_fixture(args.fixture, depth_fn=blender_depth_fn(renderer), frames_per_video=4,
                                 wrong_pose_frames={(60, 2): {"object": 0, "translation_m": (0.03, 0.0, 0.0)}})
        root = info["root"]
        print(f"wrote a YCB-Video fixture to {root} (videos {info['videos']}; one frame with a wrong pose: 0060/000002)")
    config = YCBVConfig(frames_per_video=args.frames_per_video, videos=args.videos,
                        frame_mode="image_set" if args.image_set else "even", image_set=args.image_set,
                        frames_per_shard=args.frames_per_shard, min_visible_px=args.min_visible_px,
                        max_align_median_m=args.max_align_median_mm / 1000 if args.max_align_median_mm else None)
    report = engine.run_from_args(job(Path(root), config), args, name="xsection-ycbv")
    s = report["stats"]
    a = report["manifest"]["alignment_median_m"]
    frames_s = s.get("render_frames", 0.0)
    print(f"{args.out}: {report['num_samples']} crops from {report['items_rendered']} frames rendered "
          f"({report['items_rendered'] / frames_s if frames_s else 0.0:.2f} frames/s); skipped: "
          f"{int(s.get('objects_skipped_small', 0))} small objects, "
          f"{int(s.get('objects_rejected_alignment', 0))} badly aligned objects")
    if a["median"] is not None:
        print(f"alignment |rendered - real depth| per-object medians: median {1000 * a['median']:.2f} mm, "
              f"p90 {1000 * a['p90']:.2f} mm, worst {1000 * a['max']:.2f} mm")
    if args.preview:
        engine.print_preview(Path(args.out))
    return 0
