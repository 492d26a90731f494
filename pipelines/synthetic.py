"""Render a synthetic dataset: random views of object models over RGB-D backgrounds, as 4:3 crops in shards.

``xsection dataset --out DIR`` renders the embedded default (procedural YCB-like objects over procedural
rooms) with nothing downloaded; point ``--config`` at a YAML file to use the YCB models and NYU Depth v2.
Shard ``k`` holds samples ``[k * samples_per_shard, (k + 1) * samples_per_shard)``; each shard is written to a
temporary name and renamed when complete, so a rerun skips complete shards and redoes the rest.
"""

from __future__ import annotations

import functools
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from xsection_toolkit.dataset_spec import crop
from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.dataset_spec.camera import PinholeCamera, invert_rigid, projected_box, transform_points
from xsection_toolkit.dataset_spec.config import ConfigError, intrinsics, load_config
from xsection_toolkit.dataset_spec.scene import SAMPLING_FIELDS, LightSpec, ObjectSpec, RenderSettings, Scene

from . import compose, engine, plan

MAX_VIEW_ATTEMPTS = 8
SPLIT_CODE = {name: i for i, name in enumerate(spec.SPLITS)}


def _hashed_config(config: dict) -> dict:
    """The config minus keys that do not change what a sample shows (threads, device, name)."""
    out = json.loads(json.dumps(config))
    out.get("render", {}).pop("threads", None)
    out.get("render", {}).pop("device", None)
    out.pop("name", None)
    # No held-out objects writes exactly what datasets made before the key existed: keep their hash.
    if out.get("holdout_objects") in ([], 0, 0.0):
        out.pop("holdout_objects")
    return out


class SyntheticDataset:
    """The dataset a config describes: its objects, backgrounds, plan and shard layout (no Blender needed)."""

    def __init__(self, config: dict):
        from .backgrounds import load_background_source
        from .objects import REPAIR_DEFAULT, check_models, load_object_source

        self.config = config
        objects = load_object_source(config["objects"])
        if not objects:
            raise ConfigError("field 'objects': the source holds no objects")
        # Thickness needs closed outward meshes: checked once here, before anything is rendered.
        self.objects, self.warnings = check_models(objects, config["objects"].get("repair", REPAIR_DEFAULT))
        for w in self.warnings:
            print(f"warning: {w}", file=sys.stderr)
        self._render_warnings: set[str] = set()  # of the shard being rendered
        self._printed: set[str] = set()
        bg = dict(config["background"])
        self.background_resize = bool(bg.pop("resize", False))
        self.backgrounds = None
        if bg["type"] != "none":
            if bg["type"] == "procedural":
                bg.setdefault("width", config["image"]["width"])
                bg.setdefault("height", config["image"]["height"])
                bg.setdefault("seed", config["seed"])
            self.backgrounds = load_background_source(bg)
        self.K = intrinsics(config)
        self.held_out = plan.held_out_objects(config, [o.name for o in self.objects])
        self.width, self.height = config["image"]["width"], config["image"]["height"]
        self.camera = PinholeCamera(self.K, self.width, self.height)
        self.config_hash = spec.config_hash(_hashed_config(config))
        self.crop_size = (config["crop"]["width"], config["crop"]["height"])
        self._meshes: dict[int, tuple] = {}
        self._fitted_backgrounds: dict[int, tuple] = {}
        if self.backgrounds is not None and len(self.backgrounds):
            self.background(0)  # a frame that does not fit the camera fails here, before any render

    def background(self, background_id: int) -> tuple[np.ndarray, np.ndarray, str]:
        """(rgb (H, W, 3) uint8, depth (H, W) float32 m, id) of a background fitted to the render size.

        Kept in a small cache: procedural frames cost tens of ms to ray-cast and NYU frames a file read.
        """
        if background_id not in self._fitted_backgrounds:
            if len(self._fitted_backgrounds) >= 64:
                self._fitted_backgrounds.pop(next(iter(self._fitted_backgrounds)))
            bg = self.backgrounds.get(background_id)
            rgb, depth = compose.fit_background(bg.rgb, bg.depth_m, self.width, self.height, self.background_resize,
                                                where=f"{self.backgrounds.name}: {bg.id}: field 'background'")
            self._fitted_backgrounds[background_id] = (rgb, depth, bg.id)
        return self._fitted_backgrounds[background_id]

    @property
    def num_samples(self) -> int:
        """Samples in the whole dataset (objects x views per object)."""
        return plan.num_samples(self.config, len(self.objects))

    @property
    def num_shards(self) -> int:
        """Shards the samples fill, ``samples_per_shard`` each (the last one may hold fewer)."""
        return plan.num_shards(self.config, len(self.objects))

    def plan(self, index: int, attempt: int = 0) -> plan.SamplePlan:
        """The pure-Python plan of sample ``index``; ``attempt`` > 0 re-draws a view that showed too little."""
        return plan.plan_sample(self.config, index, len(self.objects), len(self.backgrounds or ()), self.K, attempt,
                                self.held_out)

    def _mesh_info(self, object_id: int):
        """(vertices (N, 3) float64 of the mesh, its bounding-box centre (3,))."""
        if object_id not in self._meshes:
            from xsection_toolkit.dataset_spec.meshes import read_mesh

            m = read_mesh(self.objects[object_id].mesh_path)
            self._meshes[object_id] = (np.asarray(m.vertices), np.asarray(m.bounds).mean(axis=0))
        return self._meshes[object_id]

    def scene(self, p: plan.SamplePlan) -> Scene:
        """The render scene of a planned sample; the render region is the object's projected box."""
        model = self.objects[p.object_id]
        verts, centre = self._mesh_info(p.object_id)
        centring = np.eye(4)
        centring[:3, 3] = -centre
        world_from_object = p.world_from_object @ centring
        region = None
        if self.config["render"]["region"] == "crop":
            cam_pts = transform_points(invert_rigid(p.world_from_camera, "world_from_camera") @ world_from_object, verts)
            # The silhouette lies inside the projected vertices' box; +1 px covers pixel-centre rounding.
            region = projected_box(self.K, cam_pts, self.width, self.height, pad=1) or (0, 0, 1, 1)
        r = self.config["render"]
        settings = RenderSettings(samples=r["samples"], seed=p.render_seed, denoise=r["denoise"], crop=region,
                                  world_color=(1.0, 1.0, 1.0), world_strength=p.world_strength,
                                  **{k: r[k] for k in SAMPLING_FIELDS})
        lights = [LightSpec(np.array(li["position"]), li["type"], tuple(li["color"]), li["intensity"], li["radius"],
                            np.array(li["target"])) for li in p.lights]
        obj = ObjectSpec(model.mesh_path, world_from_object, model.name, model.texture_path, p.material)
        return Scene(self.camera, p.world_from_camera, [obj], lights, settings, source=f"sample {p.index}")

    # -- the engine's job protocol (pipelines.engine.ShardJob) ---------------------------------------

    source = "synthetic"

    @property
    def threads(self) -> int | None:
        """Render threads from the config (None: Blender's default)."""
        return self.config["render"]["threads"]

    @property
    def device(self) -> str:
        """Cycles device of the config (``render.device``: auto, cpu, cuda or optix)."""
        return self.config["render"]["device"]

    def shard_items(self, shard: int) -> range:
        """The global sample indices of a shard."""
        return plan.shard_indices(self.config, len(self.objects), shard)

    def render_item(self, renderer, index: int, stats: dict) -> list[dict]:
        """The one shard record of sample ``index`` (see :func:`render_sample`)."""
        return [render_sample(self, renderer, index, stats)]

    def note(self, warnings: list[str]) -> None:
        """Record renderer warnings for the shard being rendered; each is printed to stderr once per process."""
        for w in warnings:
            self._render_warnings.add(w)
            if w not in self._printed:
                self._printed.add(w)
                print(f"warning: {w}", file=sys.stderr)

    def shard_attrs(self, shard: int) -> dict:
        """HDF5 attributes of every shard: the object names and the renderer warnings of its items, as JSON."""
        # Called once per shard, after its items: the warnings gathered while rendering it go with it.
        warnings, self._render_warnings = sorted(self._render_warnings), set()
        return {"object_names": json.dumps([o.name for o in self.objects]),
                engine.WARNINGS_ATTR: json.dumps(warnings)}

    def manifest_extras(self, out: Path, entries: list[dict]) -> dict:
        """Manifest fields of this pipeline: its name, the config, the objects and the planned sample count."""
        return {"name": self.config["name"], "config": self.config, "object_names": [o.name for o in self.objects],
                "objects": [{"name": o.name, "mesh": str(o.mesh_path), "watertight": o.watertight}
                            for o in self.objects],
                "planned_samples": self.num_samples,
                "warnings": sorted(set(self.warnings) | set(engine.shard_warnings(out, entries))),
                "held_out_objects": sorted(self.objects[i].name for i in self.held_out)}


def render_sample(ds: SyntheticDataset, renderer, index: int, timings: dict | None = None) -> dict:
    """Render, composite and crop sample ``index``; returns a dict with every field of the shard spec."""
    timings = timings if timings is not None else defaultdict(float)
    for attempt in range(MAX_VIEW_ATTEMPTS):
        t = time.perf_counter()
        p = ds.plan(index, attempt)
        scene = ds.scene(p)
        timings["plan"] += time.perf_counter() - t
        result = renderer.render(scene)
        ds.note(result.warnings)
        timings["render_rgb"] += result.stats.get("rgb_s", 0.0)
        timings["render_data"] += result.stats.get("data_s", 0.0)
        timings["render_build"] += result.stats.get("build_s", 0.0)
        full = result.full_frame()
        silhouette = full["instance"] == 1
        if silhouette.sum() >= ds.config["min_visible_px"]:
            break
    else:
        raise RuntimeError(f"sample {index}: object {ds.objects[p.object_id].name} shows fewer than "
                           f"{ds.config['min_visible_px']} px in {MAX_VIEW_ATTEMPTS} views; "
                           f"lower camera.distance_m or min_visible_px")
    t = time.perf_counter()
    box = crop.crop_box_4x3(silhouette, ds.config["crop"]["margin"])
    if ds.backgrounds is not None:
        bg_rgb, bg_depth, bg_id = ds.background(p.background_id)
    else:
        bg_rgb = np.zeros((ds.height, ds.width, 3), np.uint8)
        bg_depth = np.zeros((ds.height, ds.width), np.float32)
        bg_id = None
    c = ds.config["compose"]
    rgb, depth, shift = compose.composite(full["rgb"], full["alpha"], full["depth"], silhouette, bg_rgb, bg_depth,
                                          region=box, min_gap_m=c["min_gap_m"])
    if c["depth_noise_m"] > 0 or c["hole_fraction"] > 0:
        depth = compose.corrupt_depth(depth, silhouette, np.random.default_rng(p.seed), c["depth_noise_m"],
                                      c["hole_fraction"])
    timings["compose"] += time.perf_counter() - t
    t = time.perf_counter()
    size = ds.crop_size
    sample = {
        **crop.crop_object(box, size, silhouette, rgb=rgb, depth=depth, thickness=full["thickness"]),
        "object_id": p.object_id, "crop_box": np.array(box), "K": ds.K,
        "image_size": np.array([ds.width, ds.height]), "world_from_camera": p.world_from_camera,
        "world_from_object": scene.objects[0].world_from_object, "background_id": p.background_id,
        "seed": p.seed, "sample_index": index, "split": SPLIT_CODE[p.split], "visible_px": int(silhouette.sum()),
        "sequence": -1, "frame": -1, "align_median_m": np.float32("nan"), "align_p90_m": np.float32("nan"),
        "params": {**p.params(), "attempt": attempt, "background_shift_m": shift,
                   "background": bg_id,
                   "render_region": list(result.crop)},
    }
    timings["crop"] += time.perf_counter() - t
    return sample


def job(config: dict) -> functools.partial:
    """The engine's picklable factory of the dataset a config describes."""
    return functools.partial(SyntheticDataset, config)


def run(config: dict, out: Path, shards: list[int] | None = None, workers: int = 1, progress: bool = True,
        renderer=None) -> dict:
    """Render (the listed or all) shards of ``config`` into ``out`` and write the manifest; returns a report."""
    return engine.run(job(config), out, shards, workers, progress, renderer)


def cli_add_arguments(p) -> None:
    """Add the ``xsection dataset`` options to the argparse parser ``p``."""
    p.add_argument("--config", help="YAML or JSON config (dataset_spec/config.schema.json); "
                                    "default: the embedded default objects and backgrounds")
    p.add_argument("--views-per-object", type=int, help="override views_per_object")
    p.add_argument("--samples-per-shard", type=int, help="override samples_per_shard")
    p.add_argument("--samples", type=int, help="override render.samples (RGB samples per pixel)")
    p.add_argument("--region", choices=["crop", "full"], help="render only the crop region (default) or the full frame")
    p.add_argument("--device", choices=["auto", "cpu", "cuda", "optix"],
                   help="override render.device (auto: a GPU when Cycles sees one, else the CPU)")
    engine.add_run_arguments(p)


def config_from_args(args) -> dict:
    """The validated config of ``--config`` with the command-line overrides applied."""
    # ``is not None``: 0 is a value (rejected by the schema with the field's name), not "unset".
    for flag, value in (("--views-per-object", args.views_per_object), ("--samples-per-shard", args.samples_per_shard),
                        ("--samples", args.samples)):
        if value is not None and value < 1:
            raise ConfigError(f"{flag} {value}: must be at least 1")
    overrides: dict = {}
    if args.views_per_object is not None:
        overrides["views_per_object"] = args.views_per_object
    if args.samples_per_shard is not None:
        overrides["samples_per_shard"] = args.samples_per_shard
    render = {k: v for k, v in (("samples", args.samples), ("region", args.region),
                                ("device", getattr(args, "device", None))) if v is not None}
    if render:
        overrides["render"] = render
    return load_config(args.config, overrides)


def cli_run(args) -> int:
    """Run ``xsection dataset`` with parsed ``args`` and print a summary; returns the exit status."""
    config = config_from_args(args)
    report = engine.run_from_args(job(config), args, name=f"xsection-{config['name']}")
    stages = {k: v for k, v in report["stats"].items() if k not in ("samples", "items", "skipped_shards", "stale_temporaries_removed")}
    busy = sum(stages.values()) or 1.0
    print(f"{report['out']}: {report['num_samples']} samples in the manifest"
          f"{'' if report['complete'] else ' (incomplete: some shards not rendered yet)'}; rendered "
          f"{report['samples_rendered']} in {report['wall_s']:.1f} s ({report['crops_per_s']:.2f} crops/s)")
    if report["samples_rendered"]:
        print("time per stage: " + ", ".join(f"{k} {100 * v / busy:.0f}%" for k, v in sorted(stages.items())))
    if args.preview:
        engine.print_preview(Path(args.out))
    return 0
