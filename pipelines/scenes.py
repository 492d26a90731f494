"""Render full-frame multi-object scenes in the BOP layout: ``xsection scenes --config CFG --out DIR``.

Each scene is a few objects resting on a support plane, placed by the clutter placement
(:class:`~xsection_toolkit.pipelines.clutter.ClutterPlanner`: stable poses, footprints that never meet, the
first view's occluders), seen from ``scenes.views_per_scene`` cameras drawn like the synthetic pipeline's
views (``camera`` ranges, :func:`~xsection_toolkit.pipelines.plan.plan_sample`), over the configured
background (procedural rooms, or none). Every view is rendered on the full frame (RGB, depth, instance ids,
thickness, amodal masks) and written as BOP files (``dataset_spec/bop.py`` holds the layout, the records and
the 16-bit scales): RGB, depth, amodal and visible masks per object, COCO RLE annotations, and the extras
``thickness/``, ``back_depth/`` and, with ``render.layers: L`` > 1, ``layers/`` (L solid intervals per pixel); ``DIR/models/`` holds every object's mesh in millimetres.

Through the shard engine: engine shard ``k`` is the chunk of scenes ``[k * scenes_per_chunk, ...)``. A chunk's
scenes are written first, then its marker ``DIR/shards/shard-<k>.h5`` (a shard without samples that records
the config hash and the scene count), so a rerun skips complete chunks and renders a broken one again, and
``--workers`` / ``--slurm`` split the chunks. Every scene is a pure function of the config and its id.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from xsection_toolkit.dataset_spec import bop
from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.dataset_spec.camera import PinholeCamera, invert_rigid, transform_points
from xsection_toolkit.dataset_spec.config import ConfigError, intrinsics, load_config, merge, read_config_file
from xsection_toolkit.dataset_spec.files import atomic_write, write_bytes_atomic
from xsection_toolkit.dataset_spec.scene import SAMPLING_FIELDS, LightSpec, ObjectSpec, RenderSettings, Scene
from xsection_toolkit.pipelines import compose, engine, plan
from xsection_toolkit.pipelines.clutter import MIN_CAMERA_CLEARANCE_M, PLANE_COLOR, ClutterPlanner, Placement

#: The random stream of a scene's own draws (its target object), apart from ``plan``'s streams.
STREAM_SCENE = 5
#: Camera draws per view before a scene whose objects crowd every drawn camera is an error.
MAX_VIEW_ATTEMPTS = 16
#: The passes of every view: the all-hits data render (amodal masks) and the RGB render.
PASSES = ("rgb", "depth", "instance", "thickness", "amodal")

#: The ``scenes`` section of a scenes config; everything else is a synthetic dataset config
#: (``dataset_spec/config.schema.json``), whose ``clutter`` section the pipeline sets (enabled, on a support
#: plane, distractors from ``objects``).
SCENES_DEFAULTS = {
    "num_scenes": 4,
    "views_per_scene": 5,
    "scenes_per_chunk": 2,
    "objects_per_scene": [3, 5],  # drawn uniformly; the first is placed, the rest are its distractors
    "split": "train_pbr",
    "depth_scale_mm": bop.DEPTH_SCALE_MM,
    "extra_scale_mm": bop.EXTRA_SCALE_MM,
}


def _check_section(s: dict, source: str) -> None:
    unknown = sorted(set(s) - set(SCENES_DEFAULTS))
    if unknown:
        raise ConfigError(f"{source}: field 'scenes': unknown key(s) {unknown}; known {sorted(SCENES_DEFAULTS)}")
    for key in ("num_scenes", "views_per_scene", "scenes_per_chunk"):
        if isinstance(s[key], bool) or not isinstance(s[key], int) or s[key] < 1:
            raise ConfigError(f"{source}: field 'scenes.{key}': must be an integer >= 1, got {s[key]!r}")
    lo_hi = s["objects_per_scene"]
    if (not isinstance(lo_hi, (list, tuple)) or len(lo_hi) != 2 or not all(isinstance(v, int) for v in lo_hi)
            or not 1 <= lo_hi[0] <= lo_hi[1]):
        raise ConfigError(f"{source}: field 'scenes.objects_per_scene': expected [low, high] integers with "
                          f"1 <= low <= high, got {lo_hi!r}")
    for key in ("depth_scale_mm", "extra_scale_mm"):
        if isinstance(s[key], bool) or not isinstance(s[key], (int, float)) or not 0 < s[key] < 1e3:
            raise ConfigError(f"{source}: field 'scenes.{key}': must be a positive number (mm per PNG unit)")
    if not isinstance(s["split"], str) or not s["split"] or "/" in s["split"]:
        raise ConfigError(f"{source}: field 'scenes.split': must be a folder name, got {s['split']!r}")


def load_scenes_config(path: Path | str | None = None, overrides: dict | None = None) -> dict:
    """The validated config of a scenes YAML/JSON file (None: the defaults), with ``overrides`` merged in.

    Returns the synthetic dataset config (``load_config``) plus its ``scenes`` section. Raises
    :class:`ConfigError` naming the file and the field.
    """
    # The dataset configs' strict reader (duplicate keys and alias bombs refused, paths resolved against the
    # file's folder); the file then reaches load_config as overrides, past its ``scenes`` section.
    data = read_config_file(path) if path is not None else {}
    source = str(path) if path is not None else "<defaults>"
    data = merge(data, overrides or {})
    section = {**SCENES_DEFAULTS, **(data.pop("scenes", None) or {})}
    _check_section(section, source)
    if "clutter" in data:
        raise ConfigError(f"{source}: field 'clutter': set by the scenes pipeline (use scenes.objects_per_scene)")
    lo, hi = section["objects_per_scene"]
    data["clutter"] = {"enabled": True, "support_plane": True, "source": "same", "distractors": [lo - 1, hi - 1],
                       "occlusion": [0.0, 1.0]}
    config = load_config(None, data)
    if (config.get("output") or {}).get("format", "hdf5") != "hdf5":
        raise ConfigError(f"{source}: field 'output.format': xsection scenes writes the BOP layout; "
                          f"output.format is for xsection dataset")
    if config["object_pose"]["scale"] != [1.0, 1.0]:
        # A BOP model is one rigid mesh: a scaled instance would need a model of its own.
        raise ConfigError(f"{source}: field 'object_pose.scale': BOP poses are rigid; must be [1.0, 1.0]")
    config["scenes"] = section
    return config


@dataclass
class ScenePlan:
    """Everything random about one scene, drawn before rendering (a pure function of config and scene id).

    views : list of :class:`~xsection_toolkit.pipelines.plan.SamplePlan`, one per camera (its
    ``world_from_camera`` (4, 4) float64 m and ``render_seed``); placement : the objects' poses (the target's
    and the distractors'); objects : (object id, (4, 4) world_from_object m, material) per object in gt order;
    the lights, world strength and background are view 0's, shared by every view of the scene.
    """

    scene_id: int
    views: list
    placement: Placement
    objects: list


class ScenesJob:
    """The BOP scenes a config describes (the engine's :class:`~xsection_toolkit.pipelines.engine.ShardJob`).

    config : :func:`load_scenes_config`'s dict; out : the output folder (scenes are written there as they are
    rendered; the engine writes the chunk markers and the manifest).
    """

    source = "synthetic"

    def __init__(self, config: dict, out: Path | str):
        from xsection_toolkit.pipelines.background_feed import background_feed
        from xsection_toolkit.pipelines.objects import REPAIR_DEFAULT, check_models
        from xsection_toolkit.pipelines.sources import load_object_source

        self.config, self.out = config, Path(out)
        self.settings = s = config["scenes"]
        found = load_object_source(config["objects"])
        if not found:
            raise ConfigError("field 'objects': the source holds no objects")
        self.objects, self.warnings = check_models(found, config["objects"].get("repair", REPAIR_DEFAULT))
        self.K = intrinsics(config)
        self.width, self.height = config["image"]["width"], config["image"]["height"]
        self.camera = PinholeCamera(self.K, self.width, self.height)
        self.crop_size = (self.width, self.height)  # full frames: the manifest's image size
        self.placer = ClutterPlanner(config, self.objects, self.K)
        self.warnings += self.placer.warnings
        hashed = json.loads(json.dumps(config))
        for key in ("threads", "device"):
            hashed["render"].pop(key, None)
        hashed.pop("name", None)
        hashed.pop("output", None)  # refused above unless hdf5: scenes configs of before the key hash as then
        self.config_hash = spec.config_hash(hashed)
        # plan_sample draws view v of scene s as sample s * V + v of one object with every view of the run.
        self._view_config = {**config, "views_per_object": s["num_scenes"] * s["views_per_scene"]}
        self.feed = background_feed(config)
        self._models_written = False
        self._render_warnings: set[str] = set()

    # -- plan --------------------------------------------------------------------------------------

    @property
    def num_scenes(self) -> int:
        """Scenes in the dataset."""
        return self.settings["num_scenes"]

    def _view(self, scene_id: int, view: int, attempt: int) -> plan.SamplePlan:
        V = self.settings["views_per_scene"]
        return plan.plan_sample(self._view_config, scene_id * V + view, 1, len(self.feed or ()), self.K, attempt)

    def scene_plan(self, scene_id: int) -> ScenePlan:
        """The plan of scene ``scene_id``: the target drawn from the scene's stream, the placement of view 0's
        camera (redrawn while that camera is below the plane), then one clear camera per further view.

        Raises ``RuntimeError`` when no camera of :data:`MAX_VIEW_ATTEMPTS` keeps clear of the objects.
        """
        if not 0 <= scene_id < self.num_scenes:
            raise IndexError(f"scene {scene_id}: the dataset has scenes 0..{self.num_scenes - 1}")
        rng = np.random.default_rng([self.config["seed"], STREAM_SCENE, scene_id])
        target = int(rng.integers(len(self.objects)))
        for attempt in range(MAX_VIEW_ATTEMPTS):
            # The placement is drawn as sample ``scene_id``'s (plan_clutter's index): one per scene.
            p0 = dataclasses.replace(self._view(scene_id, 0, attempt), index=scene_id, object_id=target,
                                     world_from_object=np.eye(4))
            placement = self.placer.place(p0)
            if placement.camera_above:
                break
        else:
            raise RuntimeError(f"scene {scene_id}: no first camera above the support plane in {MAX_VIEW_ATTEMPTS} "
                               f"draws; raise camera.elevation_deg")
        objects = [(target, placement.target_pose, p0.material)]
        objects += [(sid, pose, material) for sid, pose, material in placement.distractors]
        spheres = []
        for oid, pose, _ in objects:
            info = self.placer.info("target", oid)
            spheres.append((transform_points(pose, info.centre[None])[0], info.radius))
        views = [p0]
        for v in range(1, self.settings["views_per_scene"]):
            for attempt in range(MAX_VIEW_ATTEMPTS):
                p = self._view(scene_id, v, attempt)
                if _clear(p.world_from_camera[:3, 3], spheres, placement.plane_z):
                    views.append(p)
                    break
            else:
                raise RuntimeError(f"scene {scene_id}: view {v}: every camera of {MAX_VIEW_ATTEMPTS} draws meets an "
                                   f"object or the plane; raise camera.distance_m or camera.elevation_deg")
        return ScenePlan(scene_id, views, placement, objects)

    def scene(self, sp: ScenePlan, view: int) -> Scene:
        """The render scene of view ``view`` of a planned scene: its objects in gt order (instance ``k + 1``),
        then the support plane (instance ``len(sp.objects) + 1``); the full frame."""
        p0, p = sp.views[0], sp.views[view]
        r = self.config["render"]
        # render.layers > 1: the solid intervals come from the same all-hits data render as the amodal masks.
        passes = PASSES + (("layers",) if r["layers"] > 1 else ())
        settings = RenderSettings(samples=r["samples"], seed=p.render_seed, denoise=r["denoise"], crop=None,
                                  world_color=(1.0, 1.0, 1.0), world_strength=p0.world_strength, passes=passes,
                                  layers=r["layers"], **{k: r[k] for k in SAMPLING_FIELDS})
        lights = [LightSpec(np.array(li["position"]), li["type"], tuple(li["color"]), li["intensity"], li["radius"],
                            np.array(li["target"])) for li in p0.lights]
        specs = [ObjectSpec(self.objects[oid].mesh_path, pose, self.objects[oid].name, self.objects[oid].texture_path,
                            material) for oid, pose, material in sp.objects]
        T = np.eye(4)
        T[2, 3] = sp.placement.plane_z
        specs.append(ObjectSpec(self.placer.plane_mesh, T, "support_plane", None,
                                {"color": PLANE_COLOR, "roughness": 0.8, "hue_shift": sp.placement.plane_hue}))
        return Scene(self.camera, p.world_from_camera, specs, lights, settings,
                     source=f"scene {sp.scene_id} view {view}")

    # -- render and write --------------------------------------------------------------------------

    def render_view(self, renderer, sp: ScenePlan, view: int, stats: dict) -> dict:
        """The BOP images and records of one view (nothing written yet): PNG arrays by relative path, and the
        camera, gt and gt-info records. Raises :class:`~xsection_toolkit.dataset_spec.bop.BopError` for a value
        that does not fit its 16-bit PNG (``dataset_spec/bop.py``'s range rule)."""
        s, n = self.settings, len(sp.objects)
        scene = self.scene(sp, view)
        result = renderer.render(scene)
        self._note(result.warnings)
        for key in ("rgb_s", "data_s", "build_s"):
            stats[f"render_{key[:-2]}"] += result.stats.get(key, 0.0)
        t = time.perf_counter()
        frame = result.full_frame()
        inst, depth_m, thick_m = frame["instance"], frame["depth"], frame["thickness"]
        rendered = inst > 0
        if self.feed is not None:
            bg_rgb, bg_depth, _ = self.feed.get(sp.views[0].background_id)
        else:
            bg_rgb = np.zeros((self.height, self.width, 3), np.uint8)
            bg_depth = np.zeros((self.height, self.width), np.float32)
        rgb, depth_c, _ = compose.composite(frame["rgb"], frame["alpha"], depth_m, rendered, bg_rgb, bg_depth,
                                            min_gap_m=self.config["compose"]["min_gap_m"])
        where = f"scene {sp.scene_id} image {view}"
        depth_u16 = np.where(rendered, bop.to_uint16(np.where(rendered, depth_m, 0.0) * 1000.0, s["depth_scale_mm"],
                                                     f"{where}: depth"),
                             bop.to_uint16(np.where(rendered, 0.0, depth_c) * 1000.0, s["depth_scale_mm"],
                                           f"{where}: background depth", clip_to_zero=True))
        on_object = rendered & (inst <= n)
        thick_mm = np.where(on_object, thick_m, 0.0) * 1000.0
        back_mm = np.where(on_object, depth_m + thick_m, 0.0) * 1000.0
        images = {f"{bop.RGB_DIR}/{bop.image_name(view)}": rgb[..., ::-1],
                  f"{bop.DEPTH_DIR}/{bop.image_name(view)}": depth_u16,
                  f"{bop.THICKNESS_DIR}/{bop.image_name(view)}":
                      bop.to_uint16(thick_mm, s["extra_scale_mm"], f"{where}: thickness"),
                  f"{bop.BACK_DEPTH_DIR}/{bop.image_name(view)}":
                      bop.to_uint16(back_mm, s["extra_scale_mm"], f"{where}: back_depth")}
        num_layers = self.config["render"]["layers"]
        if num_layers > 1:  # (H, W, L, 2) m -> (L, 2, H, W) mm on the objects' pixels, as the other extras
            layers_mm = np.where(on_object[..., None, None], frame["layers"], 0.0).transpose(2, 3, 0, 1) * 1000.0
            images.update(bop.layer_images(view, layers_mm, s["extra_scale_mm"], where))
        stored_depth_mm = depth_u16.astype(np.float64) * s["depth_scale_mm"]
        cam_from_world = invert_rigid(scene.world_from_camera, "world_from_camera")
        gts, infos, visibles = [], [], []
        for k, (oid, pose, _) in enumerate(sp.objects):
            visible, amodal = inst == k + 1, frame["amodal"][k] > 0
            images[f"{bop.MASK_DIR}/{bop.mask_name(view, k)}"] = amodal.astype(np.uint8) * 255
            images[f"{bop.MASK_VISIB_DIR}/{bop.mask_name(view, k)}"] = visible.astype(np.uint8) * 255
            gts.append(bop.gt_record(cam_from_world @ pose, oid + 1))
            infos.append(bop.gt_info_record(amodal, visible, stored_depth_mm))
            visibles.append((oid + 1, visible))
        stats["compose"] += time.perf_counter() - t
        return {"images": images, "camera": bop.camera_record(self.K, scene.world_from_camera, s["depth_scale_mm"],
                                                              s["extra_scale_mm"], num_layers),
                "gt": gts, "gt_info": infos, "coco": {"im_id": view, "width": self.width, "height": self.height,
                                                      "objects": visibles}}

    def write_scene(self, scene_id: int, views: list[dict]) -> Path:
        """Write the rendered ``views`` of scene ``scene_id`` (:meth:`render_view`) as its BOP folder: the images,
        then the JSON records (each file atomically); returns the folder."""
        folder = bop.scene_dir(self.out, self.settings["split"], scene_id)
        if folder.exists():  # a chunk rendered again: nothing of an older config may stay
            shutil.rmtree(folder)
        for v in views:
            for rel, array in v["images"].items():
                (folder / rel).parent.mkdir(parents=True, exist_ok=True)
                _write_png(folder / rel, array)
        names = {i + 1: o.name for i, o in enumerate(self.objects)}
        spec.write_json_atomic(folder / bop.SCENE_CAMERA, {str(i): v["camera"] for i, v in enumerate(views)})
        spec.write_json_atomic(folder / bop.SCENE_GT, {str(i): v["gt"] for i, v in enumerate(views)})
        spec.write_json_atomic(folder / bop.SCENE_GT_INFO, {str(i): v["gt_info"] for i, v in enumerate(views)})
        spec.write_json_atomic(folder / bop.SCENE_GT_COCO, bop.coco_record([v["coco"] for v in views], names))
        return folder

    def write_models(self) -> None:
        """``models/obj_<id>.ply`` (each object's mesh file scaled to mm, the frame it is rendered in: its poses
        map these points) and ``models_info.json``."""
        import trimesh

        from xsection_toolkit.dataset_spec.meshes import read_mesh

        (self.out / bop.MODELS_DIR).mkdir(parents=True, exist_ok=True)
        info = {}
        for i, model in enumerate(self.objects):
            mesh = read_mesh(model.mesh_path)
            mm = trimesh.Trimesh(np.asarray(mesh.vertices) * 1000.0, np.asarray(mesh.faces), process=False)
            write_bytes_atomic(bop.model_path(self.out, i + 1), mm.export(file_type="ply"))
            info[str(i + 1)] = bop.models_info_record(mm.vertices)
        spec.write_json_atomic(self.out / bop.MODELS_DIR / bop.MODELS_INFO, info)
        self._models_written = True

    # -- the engine's job protocol -----------------------------------------------------------------

    @property
    def threads(self) -> int | None:
        """Render threads from the config (None: the engine decides)."""
        return self.config["render"]["threads"]

    @property
    def device(self) -> str:
        """Cycles device of the config (``render.device``)."""
        return self.config["render"]["device"]

    @property
    def num_shards(self) -> int:
        """Chunks of ``scenes_per_chunk`` scenes (the last may hold fewer)."""
        per = self.settings["scenes_per_chunk"]
        return (self.num_scenes + per - 1) // per

    def shard_items(self, shard: int) -> range:
        """The scene ids of chunk ``shard``."""
        per = self.settings["scenes_per_chunk"]
        return range(shard * per, min((shard + 1) * per, self.num_scenes))

    def render_item(self, renderer, scene_id: int, stats: dict) -> list[dict]:
        """Render every view of scene ``scene_id`` and write its BOP folder; no shard samples (the chunk's
        marker shard holds none)."""
        if not self._models_written and not (self.out / bop.MODELS_DIR / bop.MODELS_INFO).exists():
            self.write_models()
        t = time.perf_counter()
        sp = self.scene_plan(scene_id)
        stats["plan"] += time.perf_counter() - t
        views = [self.render_view(renderer, sp, v, stats) for v in range(len(sp.views))]
        t = time.perf_counter()
        self.write_scene(scene_id, views)
        stats["bop_write"] += time.perf_counter() - t
        stats["images"] += len(views)
        return []

    def _note(self, warnings: list[str]) -> None:
        for w in warnings:
            if w not in self._render_warnings:
                print(f"warning: {w}", file=sys.stderr)
            self._render_warnings.add(w)

    def shard_attrs(self, shard: int) -> dict:
        """Marker attributes: the chunk's scene ids and the renderer warnings of its scenes, as JSON."""
        warnings, self._render_warnings = sorted(self._render_warnings), set()
        return {"scene_ids": json.dumps(list(self.shard_items(shard))), engine.WARNINGS_ATTR: json.dumps(warnings),
                "object_names": json.dumps([o.name for o in self.objects])}

    def manifest_extras(self, out: Path, entries: list[dict]) -> dict:
        """Manifest fields: the BOP layout's split, the scenes and images written, the objects by obj_id."""
        self.write_models()  # every run ends with the models of its own config
        done = sorted(i for e in entries for i in self.shard_items(int(e["file"].split("-")[1].split(".")[0])))
        return {"name": self.config["name"], "format": "bop", "layout_version": bop.LAYOUT_VERSION,
                "split": self.settings["split"], "config": self.config, "num_layers": self.config["render"]["layers"],
                "object_names": [o.name for o in self.objects],
                "obj_ids": {str(i + 1): o.name for i, o in enumerate(self.objects)},
                "planned_scenes": self.num_scenes, "scenes_written": done,
                "num_images": len(done) * self.settings["views_per_scene"],
                "depth_scale_mm": self.settings["depth_scale_mm"], "extra_scale_mm": self.settings["extra_scale_mm"],
                "warnings": sorted(set(self.warnings) | set(engine.shard_warnings(out, entries)))}


def _clear(eye: np.ndarray, spheres: list, plane_z: float) -> bool:
    """Whether a camera at ``eye`` (3,) m is above the plane and outside every object's bounding sphere, with
    ``MIN_CAMERA_CLEARANCE_M`` to spare (the renderer refuses a camera inside an object)."""
    if eye[2] <= plane_z + MIN_CAMERA_CLEARANCE_M:
        return False
    return all(np.linalg.norm(eye - c) > r + MIN_CAMERA_CLEARANCE_M for c, r in spheres)


def _write_png(path: Path, array: np.ndarray) -> None:
    import cv2

    with atomic_write(path, keep_suffix=True) as tmp:  # cv2 picks the encoder from the suffix
        if not cv2.imwrite(str(tmp), array):
            raise OSError(f"{path}: cannot write PNG")


def job(config: dict, out: Path | str) -> functools.partial:
    """The engine's picklable factory of the scenes a config describes, written into ``out``."""
    return functools.partial(ScenesJob, config, str(out))


def run(config: dict, out: Path | str, shards: list[int] | None = None, workers: int = 1, progress: bool = True,
        renderer=None) -> dict:
    """Render (the listed or all) chunks of ``config`` into ``out``; returns the engine's report."""
    return engine.run(job(config, out), Path(out), shards, workers, progress, renderer)


def cli_add_arguments(p) -> None:
    """Add the ``xsection scenes`` options to the argparse parser ``p``."""
    p.add_argument("--config", help="YAML config: a dataset config plus a 'scenes' section (configs/scenes.yaml); "
                                    "default: the embedded default objects")
    p.add_argument("--num-scenes", type=int, help="override scenes.num_scenes")
    p.add_argument("--views", type=int, help="override scenes.views_per_scene")
    p.add_argument("--samples", type=int, help="override render.samples (RGB samples per pixel)")
    engine.add_run_arguments(p)


def cli_run(args) -> int:
    """Run ``xsection scenes`` with parsed ``args`` and print a summary; returns the exit status."""
    for flag, value in (("--num-scenes", args.num_scenes), ("--views", args.views), ("--samples", args.samples)):
        if value is not None and value < 1:
            raise ConfigError(f"{flag} {value}: must be at least 1")
    section = {k: v for k, v in (("num_scenes", args.num_scenes), ("views_per_scene", args.views)) if v is not None}
    overrides: dict = {"scenes": section} if section else {}
    if args.samples is not None:
        overrides["render"] = {"samples": args.samples}
    config = load_scenes_config(args.config, overrides)
    report = engine.run_from_args(job(config, args.out), args, name=f"xsection-scenes-{config['name']}")
    images = int(report["stats"].get("images", 0))
    rate = images / report["wall_s"] if images else 0.0
    print(f"{report['out']}: {len(report['manifest']['scenes_written'])} of {config['scenes']['num_scenes']} scenes "
          f"in {config['scenes']['split']}/; rendered {images} images in {report['wall_s']:.1f} s "
          f"({rate:.2f} frames/s)")
    if args.preview:  # the chunk markers hold no samples for a contact sheet: one view per frame instead
        from xsection_toolkit.pipelines.view import write_bop_views

        for path in write_bop_views(Path(args.out), count=4):
            print(f"wrote {path}")
    return 0
