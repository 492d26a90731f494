"""Render a synthetic dataset: random views of object models over RGB-D backgrounds, as 4:3 crops in shards.

``xsection dataset --out DIR`` renders the embedded default (procedural YCB-like objects over procedural
rooms) with nothing downloaded; point ``--config`` at a YAML file to use the YCB models and NYU Depth v2.
Shard ``k`` holds samples ``[k * samples_per_shard, (k + 1) * samples_per_shard)``; each shard is written to a
temporary name and renamed when complete, so a rerun skips complete shards and redoes the rest.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import sys
import time
from collections import defaultdict
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np

from xsection_toolkit.dataset_spec import crop
from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.dataset_spec.camera import PinholeCamera, invert_rigid, projected_box, transform_points
from xsection_toolkit.dataset_spec.config import ConfigError, intrinsics, load_config
from xsection_toolkit.dataset_spec.scene import (
    PASSES,
    SAMPLING_FIELDS,
    LightSpec,
    ObjectSpec,
    RenderSettings,
    Scene,
)
from xsection_toolkit.pipelines import clutter as clutter_geometry
from xsection_toolkit.pipelines import compose, engine, plan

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
    # Likewise for the keys of clutter and multi-layer thickness: off writes what came before them.
    if not out.get("clutter", {}).get("enabled", False):
        out.pop("clutter", None)
    if out.get("render", {}).get("layers", 1) == 1:
        out.get("render", {}).pop("layers", None)
    if out.get("render", {}).get("sampling_pattern", "tabulated_sobol") == "tabulated_sobol":
        out.get("render", {}).pop("sampling_pattern", None)
    if out.get("render", {}).get("rgb_grid", "frame") == "frame":
        out.get("render", {}).pop("rgb_grid", None)
    if out.get("background", {}).get("type") == "procedural":
        # Rooms made since their per-pixel noise was re-keyed in row blocks (so that a crop's window can be made
        # alone) differ pixel by pixel from older ones: older output folders are not resumed with them.
        out["background"]["pixel_noise"] = "row_blocks"
    return out


class SyntheticDataset:
    """The dataset a config describes: its objects, backgrounds, plan and shard layout (no Blender needed)."""

    def __init__(self, config: dict):
        from xsection_toolkit.pipelines.backgrounds import load_background_source
        from xsection_toolkit.pipelines.objects import REPAIR_DEFAULT, check_models, load_object_source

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
        self.clutter_config = config.get("clutter", {"enabled": False})
        self.distractor_objects: list = []
        self._placement_info: dict[Path, clutter_geometry.MeshInfo] = {}
        if self.clutter_config["enabled"]:
            self._init_clutter(config, load_object_source, check_models, REPAIR_DEFAULT)
        self._fitted_backgrounds: dict[int, tuple] = {}
        # Backgrounds of coming samples, fitted on one thread while Cycles renders (numpy and cv2 release the GIL).
        self._prefetcher: ThreadPoolExecutor | None = None
        self._pending_backgrounds: dict[int, Future] = {}
        # A source that makes a window of a frame at the camera's size (the procedural rooms) is asked for the
        # crop's window only: a fraction of a frame's cost, so neither cached nor prefetched.
        self.windowed_backgrounds = (getattr(self.backgrounds, "supports_window", False)
                                     and (self.backgrounds.width, self.backgrounds.height) == (self.width, self.height))
        if self.backgrounds is not None and len(self.backgrounds) and not self.windowed_backgrounds:
            self.background(0)  # a frame that does not fit the camera fails here, before any render

    def _init_clutter(self, config, load_object_source, check_models, repair_default) -> None:
        cl = self.clutter_config
        if cl["support_plane"] and config["camera"]["elevation_deg"][0] <= 0:
            raise ConfigError(f"field 'clutter.support_plane': the camera must look from above the plane, but "
                              f"'camera.elevation_deg' starts at {config['camera']['elevation_deg'][0]} (make it > 0)")
        if cl["source"] == "same":
            self.distractor_objects = self.objects
        else:
            found = load_object_source(cl["source"])
            if not found:
                raise ConfigError("field 'clutter.source': the source holds no objects")
            self.distractor_objects, warnings = check_models(found, cl["source"].get("repair", repair_default))
            self.warnings = list(self.warnings) + [f"clutter.source: {w}" for w in warnings]
        if cl["distractors"][1] > 0 and not self.distractor_objects:
            raise ConfigError("field 'clutter.source': no usable distractor objects")
        from xsection_toolkit.pipelines.objects import default_cache_dir

        self.plane_mesh = clutter_geometry.plane_mesh_path(default_cache_dir()) if cl["support_plane"] else None

    def placement_info(self, kind: str, object_id: int) -> clutter_geometry.MeshInfo:
        """Bounding sphere and resting poses of a target (``kind`` "target") or distractor ("distractor") object."""
        model = (self.objects if kind == "target" else self.distractor_objects)[object_id]
        if model.mesh_path not in self._placement_info:  # by mesh: "same" distractors share the targets' entries
            from xsection_toolkit.dataset_spec.meshes import read_mesh

            self._placement_info[model.mesh_path] = clutter_geometry.mesh_info(
                read_mesh(model.mesh_path), rest_poses=self.clutter_config["support_plane"])
        return self._placement_info[model.mesh_path]

    def clutter(self, p: plan.SamplePlan, render_attempt: int = 0) -> clutter_geometry.Placement:
        """The placement of sample ``p``'s distractors whose projected occlusion is nearest the drawn goal.

        Candidates are drawn in order (``clutter.placement_attempts`` at most); the first whose projected
        estimate lies within 0.05 of the goal and inside ``clutter.occlusion`` ends the search, otherwise the
        nearest in-range (then nearest overall) candidate is kept. Deterministic: a function of the config, the
        plan and ``render_attempt``.
        """
        cl = self.clutter_config
        lo, hi = cl["occlusion"]
        target = self.placement_info("target", p.object_id)
        sources = [self.placement_info("distractor", i) for i in range(len(self.distractor_objects))]
        best, best_score = None, None
        for candidate in range(cl["placement_attempts"]):
            draw = plan.plan_clutter(self.config, p.index, p.attempt, render_attempt, candidate)
            placement = clutter_geometry.place(draw, p.world_from_object, target, sources, p.world_from_camera,
                                               cl["support_plane"])
            placement.estimate = clutter_geometry.projected_occlusion(placement, target, sources, self.K,
                                                                      p.world_from_camera)
            # Too few distractors (spheres that met) or an estimate outside the range rank behind any that fit.
            score = (len(placement.distractors) < cl["distractors"][0], not lo <= placement.estimate <= hi,
                     abs(placement.estimate - draw.goal))
            if best_score is None or score < best_score:
                best, best_score = placement, score
            if score[:2] == (False, False) and score[2] <= 0.05:
                break
        return best

    def background(self, background_id: int, window: tuple[int, int, int, int] | None = None
                   ) -> tuple[np.ndarray, np.ndarray, str]:
        """(rgb (H, W, 3) uint8, depth (H, W) float32 m, id) of a background fitted to the render size.

        ``window`` (x0, y0, x1, y1) px: only that part is needed. With :attr:`windowed_backgrounds` only it is
        made (the arrays are 0 elsewhere; each pixel in it is the whole frame's); otherwise the whole frame,
        kept in a small cache: procedural frames cost about 0.1 s to ray-cast and NYU frames a file read.
        """
        if window is not None and self.windowed_backgrounds:
            bg = self.backgrounds.get(background_id, window)
            return bg.rgb, bg.depth_m, bg.id
        if background_id not in self._fitted_backgrounds:
            pending = self._pending_backgrounds.pop(background_id, None)
            fitted = pending.result() if pending is not None else self._fit_background(background_id)
            if len(self._fitted_backgrounds) >= 64:
                self._fitted_backgrounds.pop(next(iter(self._fitted_backgrounds)))
            self._fitted_backgrounds[background_id] = fitted
        return self._fitted_backgrounds[background_id]

    def background_window_async(self, background_id: int, window: tuple[int, int, int, int]) -> Future:
        """Start making ``window`` of background ``background_id`` on the helper thread (a source with
        :attr:`windowed_backgrounds` only); the Future's result is what :meth:`background` returns for it."""
        if not self.windowed_backgrounds:
            raise ValueError(f"{self.backgrounds.name if self.backgrounds else 'no background'}: makes no windows")
        if self._prefetcher is None:
            self._prefetcher = ThreadPoolExecutor(1, thread_name_prefix="xsection-background")
        return self._prefetcher.submit(self.background, background_id, window)

    def prefetch_background(self, background_id: int) -> None:
        """Start fitting background ``background_id`` on a helper thread; :meth:`background` then waits for it
        (and raises what it raised). Procedural rooms cost about 0.1 s each, which then overlaps the render."""
        if (self.backgrounds is None or background_id in self._fitted_backgrounds
                or background_id in self._pending_backgrounds):
            return
        if len(self._pending_backgrounds) >= 2:  # a prefetch nobody asked for (the next sample went elsewhere)
            self._pending_backgrounds.pop(next(iter(self._pending_backgrounds)))
        if self._prefetcher is None:
            self._prefetcher = ThreadPoolExecutor(1, thread_name_prefix="xsection-background")
        self._pending_backgrounds[background_id] = self._prefetcher.submit(self._fit_background, background_id)

    def wait_for_prefetch(self) -> None:
        """Block until every background :meth:`prefetch_background` started is fitted (a benchmark charges it to
        the sample that started it); a failed fit raises later, in :meth:`background`."""
        for pending in list(self._pending_backgrounds.values()):
            pending.exception()

    def _fit_background(self, background_id: int) -> tuple[np.ndarray, np.ndarray, str]:
        bg = self.backgrounds.get(background_id)
        rgb, depth = compose.fit_background(bg.rgb, bg.depth_m, self.width, self.height, self.background_resize,
                                            where=f"{self.backgrounds.name}: {bg.id}: field 'background'")
        return rgb, depth, bg.id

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

    def scene(self, p: plan.SamplePlan, placement: clutter_geometry.Placement | None = None,
              region: tuple | None = None) -> Scene:
        """The render scene of a planned sample; the render region is the target's projected box.

        With a clutter ``placement`` the target takes its pose from it (a resting pose on a support plane) and
        the distractors follow it, then the support plane, so the target keeps instance id 1; the region is then
        the 4:3 crop box of the target's projected box, since the crop shows what lies around the target too.
        ``region`` (x0, y0, x1, y1) px overrides the region (crop mode only).
        """
        model = self.objects[p.object_id]
        verts, centre = self._mesh_info(p.object_id)
        if placement is not None:
            world_from_object = placement.target_pose
        else:
            centring = np.eye(4)
            centring[:3, 3] = -centre
            world_from_object = p.world_from_object @ centring
        if self.config["render"]["region"] != "crop":
            region = None
        elif region is None:
            cam_pts = transform_points(invert_rigid(p.world_from_camera, "world_from_camera") @ world_from_object, verts)
            # The silhouette lies inside the projected vertices' box; +1 px covers pixel-centre rounding.
            region = projected_box(self.K, cam_pts, self.width, self.height, pad=1) or (0, 0, 1, 1)
            if placement is not None:
                box = crop.crop_box_4x3(tuple(float(v) for v in region), self.config["crop"]["margin"])
                region = crop.render_region(box, self.width, self.height) or region
        r = self.config["render"]
        # Amodal masks (clutter) and the solid intervals (layers > 1) come from the renderer's all-hits data
        # render; without them the data render is the first-exit one, as before.
        passes = PASSES + (("amodal",) if placement is not None else ()) + (("layers",) if r["layers"] > 1 else ())
        settings = RenderSettings(samples=r["samples"], seed=p.render_seed, denoise=r["denoise"], crop=region,
                                  world_color=(1.0, 1.0, 1.0), world_strength=p.world_strength, passes=passes,
                                  layers=r["layers"], **{k: r[k] for k in SAMPLING_FIELDS})
        lights = [LightSpec(np.array(li["position"]), li["type"], tuple(li["color"]), li["intensity"], li["radius"],
                            np.array(li["target"])) for li in p.lights]
        objects = [ObjectSpec(model.mesh_path, world_from_object, model.name, model.texture_path, p.material)]
        if placement is not None:
            for sid, pose, material in placement.distractors:
                d = self.distractor_objects[sid]
                objects.append(ObjectSpec(d.mesh_path, pose, d.name, d.texture_path, material))
            if placement.plane_z is not None:
                T = np.eye(4)
                T[2, 3] = placement.plane_z
                objects.append(ObjectSpec(self.plane_mesh, T, "support_plane", None,
                                          {"color": clutter_geometry.PLANE_COLOR, "roughness": 0.8,
                                           "hue_shift": placement.plane_hue}))
        return Scene(self.camera, p.world_from_camera, objects, lights, settings, source=f"sample {p.index}")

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
        if index + 1 < self.num_samples and not self.windowed_backgrounds:
            self.prefetch_background(self.plan(index + 1).background_id)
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


#: The pixel filter of an RGB pass on the crop's grid: each crop pixel's own area, as a sensor pixel integrates.
#: Against a route-free reference (3x finer, box-averaged) it scores 38.0 dB where Cycles' default
#: Blackman-Harris 1.5 px scores 36.4 and the frame route 37.9 (BENCHMARKS.md, render quality).
CROP_GRID_FILTER = {"pixel_filter": "box", "pixel_filter_width": 1.0}


def _rgb_on_crop_grid(ds: SyntheticDataset) -> bool:
    """Whether the RGB pass is rendered after the data passes, on the crop's grid where that is coarser
    (``render.rgb_grid: crop``; crop regions without clutter, whose crop is the only view of the render)."""
    r = ds.config["render"]
    return r.get("rgb_grid", "frame") == "crop" and r["region"] == "crop" and not ds.clutter_config["enabled"]


def _render_view(ds: SyntheticDataset, renderer, p: plan.SamplePlan, placement, timings: dict,
                 region: tuple | None = None, crop_grid: bool = False):
    """Render the scene of plan ``p`` (with a clutter ``placement`` or None, over ``region`` or the default one):
    (scene, result, full-frame arrays).

    With ``crop_grid`` the RGB pass is left to :func:`render_rgb` unless the crop surely takes the frame's grid:
    the silhouette lies inside the region, so the crop box of the region bounds the crop's.
    """
    t = time.perf_counter()
    scene = ds.scene(p, placement, region)
    timings["plan"] += time.perf_counter() - t
    data_only = crop_grid and _crop_larger(ds, crop.crop_box_4x3(scene.render.crop, ds.config["crop"]["margin"]))
    passes = tuple(k for k in scene.render.passes if k != "rgb") if data_only else None
    result = renderer.render(scene, passes)
    _count(ds, result, timings)
    return scene, result, result.full_frame()


def _count(ds: SyntheticDataset, result, timings: dict) -> None:
    ds.note(result.warnings)
    timings["render_rgb"] += result.stats.get("rgb_s", 0.0)
    timings["render_data"] += result.stats.get("data_s", 0.0)
    timings["render_build"] += result.stats.get("build_s", 0.0)


def _crop_larger(ds: SyntheticDataset, box) -> bool:
    """Whether a crop box is larger than the crop (the crop shrinks it; the 4:3 box and crop scale alike)."""
    return box[2] - box[0] > ds.crop_size[0]


def render_rgb(ds: SyntheticDataset, renderer, scene, region: tuple, box, full: dict, timings: dict):
    """The RGB pass of a view whose data passes are rendered (:func:`_rgb_on_crop_grid`).

    A crop box larger than the crop: rendered on the crop's own pixels (``crop.crop_grid_camera``) over the
    part that ``region`` (the data render's, full-frame px) covers, returned as (rgb (ch, cw, 3) uint8
    straight alpha, alpha (ch, cw) float32). Otherwise on the frame's pixels like the data passes: put into
    ``full`` ("rgb", "alpha"), returns None.
    """
    if not _crop_larger(ds, box):  # the crop enlarges: the frame's pixels are the finer grid
        result = renderer.render(scene, ("rgb",))
        _count(ds, result, timings)
        full.update({k: v for k, v in result.full_frame().items() if k in ("rgb", "alpha")})
        return None
    on_grid, (a0, b0, a1, b1) = crop_grid_scene(ds, scene, region, box)
    result = renderer.render(on_grid, ("rgb",))
    _count(ds, result, timings)
    grid = result.full_frame()
    return grid["rgb"][b0:b1, a0:a1], grid["alpha"][b0:b1, a0:a1]


def crop_grid_scene(ds: SyntheticDataset, scene, region: tuple, box, size: tuple[int, int] | None = None):
    """``scene`` with its RGB pass on the pixel grid of crop ``box`` at ``size`` (default the crop size; a
    multiple of it for a finer reference) over the part ``region`` (full-frame px) covers, box-filtered per
    grid pixel: (scene, (a0, b0, a1, b1) where the crop's pixels lie in that grid's frame)."""
    size = size or ds.crop_size
    K_grid, grid_size, (a0, b0, a1, b1) = crop.crop_grid_camera(ds.K, ds.width, ds.height, box, size)
    ra0, rb0, ra1, rb1 = crop.region_in_crop(region, box, size)  # the silhouette is in both: they meet
    settings = dataclasses.replace(scene.render, rgb_camera=PinholeCamera(K_grid, *grid_size),
                                   rgb_crop=(a0 + ra0, b0 + rb0, a0 + ra1, b0 + rb1), **CROP_GRID_FILTER)
    return dataclasses.replace(scene, render=settings), (a0, b0, a1, b1)


def render_sample(ds: SyntheticDataset, renderer, index: int, timings: dict | None = None) -> dict:
    """Render, composite and crop sample ``index``; returns a dict with every field of the shard spec.

    With clutter, each view gets up to ``clutter.render_attempts`` placements: the first whose measured
    occluded fraction lies in ``clutter.occlusion`` is kept, else the one nearest the range (recorded with a
    warning in the shard's ``warnings``).
    """
    timings = timings if timings is not None else defaultdict(float)
    cl = ds.clutter_config
    layers = ds.config["render"].get("layers", 1)
    lo, hi = cl["occlusion"] if cl["enabled"] else (0.0, 1.0)
    best, best_miss = None, None
    on_crop_grid = _rgb_on_crop_grid(ds)
    for attempt in range(MAX_VIEW_ATTEMPTS):
        t = time.perf_counter()
        p = ds.plan(index, attempt)
        timings["plan"] += time.perf_counter() - t
        for render_attempt in range(cl["render_attempts"] if cl["enabled"] else 1):
            placement = None
            if cl["enabled"]:
                t = time.perf_counter()
                placement = ds.clutter(p, render_attempt)
                timings["clutter_plan"] += time.perf_counter() - t
                if not placement.camera_above:  # jitter or roll took the camera under the support plane
                    break
            scene, result, full = _render_view(ds, renderer, p, placement, timings, crop_grid=on_crop_grid)
            silhouette = full["instance"] == 1
            if silhouette.sum() < ds.config["min_visible_px"]:
                continue
            amodal = full["amodal"][0] > 0 if cl["enabled"] else silhouette
            occluded = clutter_geometry.occluded_fraction(silhouette, amodal) if cl["enabled"] else 0.0
            miss = max(lo - occluded, occluded - hi, 0.0)
            if best_miss is None or miss < best_miss:
                best = (attempt, render_attempt, p, placement, scene, result, full, silhouette, amodal, occluded)
                best_miss = miss
            if miss == 0.0:
                break
        if best is not None:  # a view that shows the target: its nearest placement is kept, no new view
            break
    if best is None:
        raise RuntimeError(f"sample {index}: object {ds.objects[ds.plan(index).object_id].name} shows fewer than "
                           f"{ds.config['min_visible_px']} px in {MAX_VIEW_ATTEMPTS} views; "
                           f"lower camera.distance_m or min_visible_px"
                           + (" (or raise camera.elevation_deg above the support plane)" if cl["enabled"] else ""))
    attempt, render_attempt, p, placement, scene, result, full, silhouette, amodal, occluded = best
    if best_miss > 0.0:
        ds.note([f"clutter: occluded fraction outside clutter.occlusion [{lo}, {hi}] after "
                 f"{cl['render_attempts']} placements (nearest kept)"])
    # The crop is the target's whole silhouette (amodal), so its occluded part stays inside the crop; without
    # clutter that is the visible silhouette, as before.
    box = crop.crop_box_4x3(amodal, ds.config["crop"]["margin"])
    if cl["enabled"] and ds.config["render"]["region"] == "crop":
        need = crop.render_region(box, ds.width, ds.height)
        x0, y0, x1, y1 = result.crop
        if need is not None and not (need[0] >= x0 and need[1] >= y0 and need[2] <= x1 and need[3] <= y1):
            # The crop of the amodal silhouette reaches past the region drawn from the projected box (a thin
            # silhouette near its edge): render the same scene again over both, so the crop's context is whole.
            region = (min(need[0], x0), min(need[1], y0), max(need[2], x1), max(need[3], y1))
            scene, result, full = _render_view(ds, renderer, p, placement, timings, region)
            silhouette, amodal = full["instance"] == 1, full["amodal"][0] > 0
    # Only the crop box and its bilinear taps of the background reach the crop.
    window = crop.render_region(box, ds.width, ds.height, pad=2)
    windowed = ds.windowed_backgrounds and window is not None
    rgb_on_grid, window_made = None, None
    if on_crop_grid and result.rgb is None:
        if windowed:  # made on the helper thread while Cycles renders
            window_made = ds.background_window_async(p.background_id, window)
        rgb_on_grid = render_rgb(ds, renderer, scene, result.crop, box, full, timings)
    t = time.perf_counter()
    if ds.backgrounds is not None:
        bg_rgb, bg_depth, bg_id = (window_made.result() if window_made is not None
                                   else ds.background(p.background_id, window))
    else:
        bg_rgb = np.zeros((ds.height, ds.width, 3), np.uint8)
        bg_depth = np.zeros((ds.height, ds.width), np.float32)
        bg_id = None
    c = ds.config["compose"]
    # Distractors and the support plane are rendered objects too: they keep their depth, and the background is
    # moved behind all of them within the crop (what lies outside it, e.g. the plane's far edge, does not count,
    # so a crop-region render and a full-frame one give the same crop).
    rendered = silhouette
    if cl["enabled"]:
        rendered = np.zeros_like(silhouette)
        x0, y0, x1, y1 = crop.render_region(box, ds.width, ds.height) or (0, 0, 0, 0)
        rendered[y0:y1, x0:x1] = full["instance"][y0:y1, x0:x1] > 0
    size = ds.crop_size
    if rgb_on_grid is None:
        rgb, depth, shift = compose.composite(full["rgb"], full["alpha"], full["depth"], rendered, bg_rgb, bg_depth,
                                              region=box, min_gap_m=c["min_gap_m"])
    else:
        depth, shift = compose.composite_depth(full["depth"], rendered, bg_depth, region=box, min_gap_m=c["min_gap_m"])
        rgb, rgb_crop = None, compose.composite_rgb_crop(*rgb_on_grid, bg_rgb, box, size)
    if c["depth_noise_m"] > 0 or c["hole_fraction"] > 0:
        rng = np.random.default_rng(p.seed)
        if windowed:
            # Over the window only, where the background was made: the same numbers whatever lies outside it.
            x0, y0, x1, y1 = window
            depth[y0:y1, x0:x1] = compose.corrupt_depth(depth[y0:y1, x0:x1], silhouette[y0:y1, x0:x1], rng,
                                                        c["depth_noise_m"], c["hole_fraction"])
        else:
            depth = compose.corrupt_depth(depth, silhouette, rng, c["depth_noise_m"], c["hole_fraction"])
    timings["compose"] += time.perf_counter() - t
    t = time.perf_counter()
    params = {**p.params(), "attempt": attempt, "background_shift_m": shift, "background": bg_id,
              "render_region": list(result.crop)}
    extra = {}
    if cl["enabled"]:
        extra["occluded_fraction"] = np.float32(occluded)
        params["occlusion_estimate"] = placement.estimate
        params["clutter_attempt"] = render_attempt  # SyntheticDataset.clutter(plan, this) re-makes the placement
        params["distractors"] = [{"object": ds.distractor_objects[sid].name, "object_id": int(sid),
                                  "world_from_object": np.asarray(pose).tolist(), "material": material,
                                  "instance": k + 2}
                                 for k, (sid, pose, material) in enumerate(placement.distractors)]
        params["support_plane_z"] = placement.plane_z
    sample = {
        **crop.crop_object(box, size, silhouette, rgb=rgb, depth=depth, thickness=full["thickness"],
                           amodal=amodal if cl["enabled"] else None, layers=full.get("layers") if layers > 1 else None),
        **extra,
        "object_id": p.object_id, "crop_box": np.array(box), "K": ds.K,
        "image_size": np.array([ds.width, ds.height]), "world_from_camera": p.world_from_camera,
        "world_from_object": scene.objects[0].world_from_object, "background_id": p.background_id,
        "seed": p.seed, "sample_index": index, "split": SPLIT_CODE[p.split], "visible_px": int(silhouette.sum()),
        "sequence": -1, "frame": -1, "align_median_m": np.float32("nan"), "align_p90_m": np.float32("nan"),
        "params": params,
    }
    if rgb_on_grid is not None:  # rendered on the crop's pixels, not resampled from the frame's
        sample["rgb"] = rgb_crop
        params["rgb_grid"] = "crop"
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
    p.add_argument("--rgb-grid", choices=["crop", "frame"],
                   help="override render.rgb_grid: render the RGB of a crop larger than the crop size on the crop's own "
                        "pixels (crop, the default) or on the camera's, resampled (frame)")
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
                                ("rgb_grid", getattr(args, "rgb_grid", None)),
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
