"""YCB-Video-aligned shards: real RGB, depth and label crops paired with thickness rendered from the poses.

For every selected frame the scene is rebuilt in Blender from the meta file (models at ``poses``, the meta's
own intrinsics, the camera frame as world), and depth, instance ids and thickness are rendered at 640x480.
Each annotated object then becomes one crop: its 4:3 box from the **label** mask, real RGB and real depth
(holes kept as 0 for test-time inpainting), silhouette = ``label == class``, and the rendered thickness of
that object. Per object an alignment check compares the render of the annotated pose with the frame
(:func:`alignment`): the silhouette IoU of the rendered object and the label, and the depth error over their
union (a pixel the render misses counts as missing the real surface by its whole depth), so a lateral pose
error shows even where the shifted object overlaps itself. By default a crop with IoU below 0.8 or more than 20%
of its union off the real depth by over 2 cm is dropped (a 2 cm pose error is caught), and with it every
object of the frame whose visible region touches the rejected object's, since occlusion by a misplaced
neighbour changes that region too. The run report counts both.

The paper used 100 frames of each of the 80 training videos; videos 0048-0059 are the validation split.
"""

from __future__ import annotations

import functools
import json
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from xsection_toolkit.dataset_spec import crop
from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.dataset_spec.camera import PinholeCamera
from xsection_toolkit.dataset_spec.scene import ObjectSpec, RenderSettings, Scene
from xsection_toolkit.pipelines import engine
from xsection_toolkit.pipelines.ycbv import YCBVideo, YCBVideoError, is_validation_video

#: ``sample_index`` of a crop = frame number in the dataset * this + the crop's position in its frame.
MAX_OBJECTS_PER_FRAME = 100


@dataclass
class YCBVConfig:
    """Which YCB-Video frames become crops, and how (field comments give the defaults' reasons)."""

    frames_per_video: int = 100  # the paper: 100 frames of each training video
    videos: list | None = None  # default: every video found
    frame_mode: str = "even"  # or "image_set"
    image_set: str | None = None
    frames_per_shard: int = 20
    min_visible_px: int = 200
    max_align_median_m: float | None = None  # drop crops whose union depth error median exceeds this (0 is a threshold)
    min_align_iou: float | None = 0.8  # drop crops whose rendered silhouette and label agree less (None: no check)
    max_align_bad_fraction: float | None = 0.2  # drop crops with more of the union off the real depth (None: off)
    align_tolerance_m: float = 0.02  # a union pixel is off when |rendered - real depth| exceeds this
    align_neighbour_px: int = 3  # objects within this many pixels of a rejected one are rejected with it
    crop_width: int = crop.CROP_SIZE[0]
    crop_height: int = crop.CROP_SIZE[1]
    crop_margin: float = 1.0


def alignment(rendered_depth: np.ndarray, rendered_instance: np.ndarray, instance_id: int, class_index: int,
              real_depth: np.ndarray, label: np.ndarray, tolerance_m: float = 0.02) -> dict:
    """How well the render of one annotated object agrees with the real frame.

    All inputs (H, W): depths float32 m (0 = none), instance int (render), label int (real). Over the union of
    the rendered object and its label, where the real depth is valid, the error is ``|rendered - real|``, or
    the real depth itself where the render misses the object. Returns ``iou`` (rendered vs label silhouette),
    ``median_m``, ``p90_m`` of that error, ``bad_fraction`` (error > ``tolerance_m``), ``pixels`` (the union
    pixels measured) and ``region`` ((H, W) bool union); NaNs and 0 pixels if there is nothing to measure.
    """
    rendered = rendered_instance == instance_id
    labelled = label == class_index
    union = rendered | labelled
    iou = float((rendered & labelled).sum() / union.sum()) if union.any() else float("nan")
    measured = union & (real_depth > 0)
    out = {"iou": iou, "median_m": float("nan"), "p90_m": float("nan"), "bad_fraction": float("nan"),
           "pixels": int(measured.sum()), "region": union}
    if measured.any():
        err = np.where(rendered & (rendered_depth > 0), np.abs(rendered_depth - real_depth), real_depth)[measured]
        out.update(median_m=float(np.median(err)), p90_m=float(np.percentile(err, 90)),
                   bad_fraction=float((err > tolerance_m).mean()))
    return out


def alignment_failure(a: dict, config: "YCBVConfig") -> str | None:
    """Why an object's :func:`alignment` fails the configured thresholds (None if it passes)."""
    if config.min_align_iou is not None and not a["iou"] >= config.min_align_iou:
        return f"silhouette IoU {a['iou']:.2f} < {config.min_align_iou}"
    if config.max_align_bad_fraction is not None and not a["bad_fraction"] <= config.max_align_bad_fraction:
        return (f"{a['bad_fraction']:.0%} of the silhouette off the real depth by > "
                f"{1000 * config.align_tolerance_m:g} mm (max {config.max_align_bad_fraction:.0%})")
    if config.max_align_median_m is not None and not a["median_m"] <= config.max_align_median_m:
        return f"median depth error {1000 * a['median_m']:.1f} mm > {1000 * config.max_align_median_m:g} mm"
    return None


class YCBVPipeline:
    """The YCB-Video-aligned dataset as a shard job: real RGB-D frames, thickness rendered from the annotated poses."""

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
        self._render_warnings: set[str] = set()  # of the shard being rendered

    @property
    def num_shards(self) -> int:
        """Shards the selected frames fill, ``frames_per_shard`` each (the last may hold fewer)."""
        return (len(self.frames) + self.config.frames_per_shard - 1) // self.config.frames_per_shard

    # -- the engine's job protocol (pipelines.engine.ShardJob) ---------------------------------------

    source = "real"
    threads = None
    device = "auto"

    @property
    def crop_size(self) -> tuple[int, int]:
        """Crop size ``(width, height)`` in pixels."""
        return self.config.crop_width, self.config.crop_height

    def shard_items(self, shard: int) -> list[tuple[int, int, int]]:
        """``(frame number in the dataset, video, frame id)`` of the frames of a shard."""
        per = self.config.frames_per_shard
        return [(i, *self.frames[i]) for i in range(shard * per, min((shard + 1) * per, len(self.frames)))]

    def render_item(self, renderer, item: tuple[int, int, int], stats: dict) -> list[dict]:
        """The shard records of frame ``item`` (one per visible, well-aligned object), timing into ``stats``."""
        t = time.perf_counter()
        samples = self.render_frame(renderer, item[1], item[2], stats)
        for j, s in enumerate(samples):
            s["sample_index"] = item[0] * MAX_OBJECTS_PER_FRAME + j
        stats["render_frames"] += time.perf_counter() - t
        return samples

    def shard_attrs(self, shard: int) -> dict:
        """HDF5 attributes of every shard: the YCB-Video class names and the renderer warnings of its items, as JSON."""
        # Called once per shard, after its items: the renderer's warnings for it go with it.
        warnings, self._render_warnings = sorted(self._render_warnings), set()
        return {"object_names": json.dumps(self.data.classes), engine.WARNINGS_ATTR: json.dumps(warnings)}

    def manifest_extras(self, out: Path, entries: list[dict]) -> dict:
        """Manifest fields of this pipeline: the source, the config and the depth-alignment statistics."""
        import h5py

        align = []
        for e in entries:
            with h5py.File(Path(out) / spec.SHARD_DIR / e["file"], "r") as h5:
                align.extend(h5["align_median_m"][()].tolist())
        a = np.array([v for v in align if np.isfinite(v)])
        return {"name": "ycb-video-aligned", "config": asdict(self.config), "root": str(self.data.root),
                "object_names": self.data.classes, "warnings": engine.shard_warnings(out, entries),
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
        for w in sorted(set(result.warnings) - self._render_warnings):
            print(f"warning: {scene.source}: {w}", file=sys.stderr)
        self._render_warnings.update(result.warnings)
        stats["frames"] += 1
        samples = []
        checks, rejected = {}, set()
        for i, obj in enumerate(frame.objects):
            checks[i] = alignment(result.depth, result.instance, i + 1, obj.class_index, frame.depth_m, frame.label,
                                  c.align_tolerance_m)
            why = alignment_failure(checks[i], c)
            if why and (frame.label == obj.class_index).sum() >= c.min_visible_px:
                rejected.add(i)
                stats["objects_rejected_alignment"] += 1
                print(f"warning: {scene.source}: object {obj.class_name} dropped, pose disagrees with the frame: {why}",
                      file=sys.stderr)
        # Occlusion by a misplaced object changes its neighbours' visible regions: reject those that touch it.
        if rejected:
            from scipy import ndimage

            near = ndimage.binary_dilation(np.any([checks[i]["region"] for i in rejected], axis=0),
                                           iterations=max(c.align_neighbour_px, 1))
            for i in set(checks) - rejected:
                if (checks[i]["region"] & near).any():
                    rejected.add(i)
                    stats["objects_rejected_neighbour"] += 1
        for i, obj in enumerate(frame.objects):
            silhouette = frame.label == obj.class_index
            if silhouette.sum() < c.min_visible_px:
                stats["objects_skipped_small"] += 1
                continue
            if i in rejected:
                continue
            a = checks[i]
            box = crop.crop_box_4x3(silhouette, c.crop_margin)
            size = (c.crop_width, c.crop_height)
            own_thickness = np.where(result.instance == i + 1, result.thickness, 0.0).astype(np.float32)
            samples.append({
                **crop.crop_object(box, size, silhouette, rgb=frame.rgb, depth=frame.depth_m, thickness=own_thickness),
                "object_id": obj.class_index - 1, "crop_box": np.array(box), "K": frame.K,
                "image_size": np.array([w, h]), "world_from_camera": frame.world_from_camera,
                "world_from_object": frame.world_from_object(i), "background_id": -1, "seed": 0,
                "sample_index": -1, "split": spec.SPLIT_CODE["val" if is_validation_video(seq) else "train"],
                "visible_px": int(silhouette.sum()), "sequence": seq, "frame": frame_id,
                "align_median_m": np.float32(a["median_m"]), "align_p90_m": np.float32(a["p90_m"]),
                "params": {"class_name": obj.class_name, "align_pixels": a["pixels"], "align_iou": a["iou"],
                           "align_bad_fraction": a["bad_fraction"],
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
    """Add the ``xsection dataset-ycbv`` options to the argparse parser ``p``."""
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--root", help="YCB-Video root (data/, models/, image_sets/, classes.txt)")
    src.add_argument("--fixture", metavar="DIR", help="write a small fixture in the real layout to DIR and use it")
    p.add_argument("--frames-per-video", type=int, default=100, help="frames per video, evenly spread (default 100, as the paper)")
    p.add_argument("--videos", type=int, nargs="+", help="video numbers (default: all found)")
    p.add_argument("--image-set", help="take frames from image_sets/NAME.txt instead of spreading them evenly")
    p.add_argument("--frames-per-shard", type=int, default=20)
    p.add_argument("--min-visible-px", type=int, default=200, help="skip objects with fewer label pixels")
    d = YCBVConfig()
    p.add_argument("--max-align-median-mm", type=float,
                   help="also drop crops whose median rendered-vs-real depth error over the silhouette exceeds this "
                        "(0 is a threshold; default: no median threshold)")
    p.add_argument("--min-align-iou", type=float, default=d.min_align_iou,
                   help=f"drop crops whose rendered silhouette and label IoU is below this (default {d.min_align_iou}; "
                        f"negative: off)")
    p.add_argument("--max-align-bad-fraction", type=float, default=d.max_align_bad_fraction,
                   help=f"drop crops with more than this fraction of the silhouette off the real depth "
                        f"(default {d.max_align_bad_fraction}; negative: off)")
    p.add_argument("--align-tolerance-mm", type=float, default=1000 * d.align_tolerance_m,
                   help=f"depth error that makes a pixel 'off' (default {1000 * d.align_tolerance_m:g} mm)")
    engine.add_run_arguments(p)


def config_from_args(args) -> YCBVConfig:
    """The pipeline config the command line asks for; a threshold of 0 is a threshold, never "off"."""
    return YCBVConfig(frames_per_video=args.frames_per_video, videos=args.videos,
                      frame_mode="image_set" if args.image_set else "even", image_set=args.image_set,
                      frames_per_shard=args.frames_per_shard, min_visible_px=args.min_visible_px,
                      max_align_median_m=None if args.max_align_median_mm is None else args.max_align_median_mm / 1000,
                      min_align_iou=None if args.min_align_iou < 0 else args.min_align_iou,
                      max_align_bad_fraction=None if args.max_align_bad_fraction < 0 else args.max_align_bad_fraction,
                      align_tolerance_m=args.align_tolerance_mm / 1000)


def cli_run(args) -> int:
    """Run ``xsection dataset-ycbv`` with parsed ``args`` and print a summary; returns the exit status."""
    root = args.root
    if args.fixture:
        from xsection_toolkit.blender_addon.renderer import BlenderRenderer
        from xsection_toolkit.pipelines.ycbv_fixture import write_fixture

        with BlenderRenderer() as renderer:
            info = write_fixture(args.fixture, depth_fn=blender_depth_fn(renderer), frames_per_video=4,
                                 wrong_pose_frames={(60, 2): {"object": 0, "translation_m": (0.03, 0.0, 0.0)}})
        root = info["root"]
        print(f"wrote a YCB-Video fixture to {root} (videos {info['videos']}; one frame with a wrong pose: 0060/000002)")
    config = config_from_args(args)
    report = engine.run_from_args(job(Path(root), config), args, name="xsection-ycbv")
    s = report["stats"]
    a = report["manifest"]["alignment_median_m"]
    frames_s = s.get("render_frames", 0.0)
    print(f"{args.out}: {report['num_samples']} crops from {report['items_rendered']} frames rendered "
          f"({report['items_rendered'] / frames_s if frames_s else 0.0:.2f} frames/s); skipped: "
          f"{int(s.get('objects_skipped_small', 0))} small objects, "
          f"{int(s.get('objects_rejected_alignment', 0))} badly aligned objects and "
          f"{int(s.get('objects_rejected_neighbour', 0))} of their neighbours")
    if a["median"] is not None:
        print(f"alignment |rendered - real depth| per-object medians: median {1000 * a['median']:.2f} mm, "
              f"p90 {1000 * a['p90']:.2f} mm, worst {1000 * a['max']:.2f} mm")
    if args.preview:
        engine.print_preview(Path(args.out))
    return 0
