"""Render a synthetic dataset: random views of object models over RGB-D backgrounds, as 4:3 crops in shards.

``xsection dataset --out DIR`` renders the embedded default (procedural YCB-like objects over procedural
rooms) with nothing downloaded; point ``--config`` at a YAML file to use the YCB models and NYU Depth v2.
Shard ``k`` holds samples ``[k * samples_per_shard, (k + 1) * samples_per_shard)``; each shard is written to a
temporary name and renamed when complete, so a rerun skips complete shards and redoes the rest.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from dataset_spec import shards as spec
from dataset_spec.config import ConfigError, intrinsics, load_config
from dataset_spec.scene import LightSpec, ObjectSpec, RenderSettings, Scene
from xsection import __version__
from xsection.camera import PinholeCamera, project, transform_points

from . import compose, crop, plan

MAX_VIEW_ATTEMPTS = 8
SPLIT_CODE = {name: i for i, name in enumerate(spec.SPLITS)}


def _hashed_config(config: dict) -> dict:
    """The config minus keys that do not change any output (threads, name)."""
    out = json.loads(json.dumps(config))
    out.get("render", {}).pop("threads", None)
    out.pop("name", None)
    return out


class SyntheticDataset:
    """The dataset a config describes: its objects, backgrounds, plan and shard layout (no Blender needed)."""

    def __init__(self, config: dict):
        from .backgrounds import load_background_source
        from .objects import load_object_source

        self.config = config
        self.objects = load_object_source(config["objects"])
        if not self.objects:
            raise ConfigError("field 'objects': the source holds no objects")
        bg = dict(config["background"])
        self.backgrounds = None
        if bg["type"] != "none":
            if bg["type"] == "procedural":
                bg.setdefault("width", config["image"]["width"])
                bg.setdefault("height", config["image"]["height"])
                bg.setdefault("seed", config["seed"])
            self.backgrounds = load_background_source(bg)
        self.K = intrinsics(config)
        self.width, self.height = config["image"]["width"], config["image"]["height"]
        self.camera = PinholeCamera(self.K, self.width, self.height)
        self.config_hash = spec.config_hash(_hashed_config(config))
        self.crop_size = (config["crop"]["width"], config["crop"]["height"])
        self._meshes: dict[int, tuple] = {}
        self._fitted_backgrounds: dict[int, tuple] = {}

    def background(self, background_id: int) -> tuple[np.ndarray, np.ndarray, str]:
        """(rgb (H, W, 3) uint8, depth (H, W) float32 m, id) of a background fitted to the render size.

        Kept in a small cache: procedural frames cost tens of ms to ray-cast and NYU frames a file read.
        """
        if background_id not in self._fitted_backgrounds:
            if len(self._fitted_backgrounds) >= 64:
                self._fitted_backgrounds.pop(next(iter(self._fitted_backgrounds)))
            bg = self.backgrounds.get(background_id)
            rgb, depth = compose.fit_background(bg.rgb, bg.depth_m, self.width, self.height)
            self._fitted_backgrounds[background_id] = (rgb, depth, bg.id)
        return self._fitted_backgrounds[background_id]

    @property
    def num_samples(self) -> int:
        return plan.num_samples(self.config, len(self.objects))

    @property
    def num_shards(self) -> int:
        return plan.num_shards(self.config, len(self.objects))

    def plan(self, index: int, attempt: int = 0) -> plan.SamplePlan:
        return plan.plan_sample(self.config, index, len(self.objects), len(self.backgrounds or ()), self.K, attempt)

    def _mesh_info(self, object_id: int):
        """(vertices (N, 3) float64 of the mesh, its bounding-box centre (3,))."""
        if object_id not in self._meshes:
            import trimesh

            m = trimesh.load(str(self.objects[object_id].mesh_path), force="mesh", process=False)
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
            cam_pts = transform_points(np.linalg.inv(p.world_from_camera) @ world_from_object, verts)
            if np.any(cam_pts[:, 2] <= 0):
                region = (0, 0, self.width, self.height)
            else:
                uv = project(self.K, cam_pts)
                # The silhouette lies inside the projected vertices' box; +1 px covers pixel-centre rounding.
                region = crop.render_region((uv[:, 0].min() + 0.5, uv[:, 1].min() + 0.5,
                                             uv[:, 0].max() + 0.5, uv[:, 1].max() + 0.5),
                                            self.width, self.height, pad=1)
                region = region or (0, 0, 1, 1)
        r = self.config["render"]
        settings = RenderSettings(samples=r["samples"], seed=p.render_seed, denoise=r["denoise"], crop=region,
                                  world_color=(1.0, 1.0, 1.0), world_strength=p.world_strength)
        lights = [LightSpec(np.array(l["position"]), l["type"], tuple(l["color"]), l["intensity"], l["radius"],
                            np.array(l["target"])) for l in p.lights]
        obj = ObjectSpec(model.mesh_path, world_from_object, model.name, model.texture_path, p.material)
        return Scene(self.camera, p.world_from_camera, [obj], lights, settings, source=f"sample {p.index}")

    def shard_attrs(self, shard: int) -> dict:
        import bpy

        return {"source": "synthetic", "config_hash": self.config_hash, "tool_version": __version__,
                "blender_version": bpy.app.version_string, "shard_index": shard,
                "object_names": json.dumps([o.name for o in self.objects])}


def render_sample(ds: SyntheticDataset, renderer, index: int, timings: dict | None = None) -> dict:
    """Render, composite and crop sample ``index``; returns a dict with every field of the shard spec."""
    timings = timings if timings is not None else defaultdict(float)
    for attempt in range(MAX_VIEW_ATTEMPTS):
        t = time.perf_counter()
        p = ds.plan(index, attempt)
        scene = ds.scene(p)
        timings["plan"] += time.perf_counter() - t
        result = renderer.render(scene)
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
        "rgb": crop.crop_and_resize(rgb, box, size, "linear"),
        "depth": crop.crop_and_resize(depth, box, size, "depth"),
        "mask": crop.crop_and_resize(silhouette, box, size, "mask"),
        "thickness": crop.crop_and_resize(full["thickness"], box, size, "linear"),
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


def shard_is_complete(path: Path, ds: SyntheticDataset, shard: int) -> bool:
    """A shard under its final name with this config's hash and the planned sample count."""
    expected = len(plan.shard_indices(ds.config, len(ds.objects), shard))
    return spec.shard_is_current(path, ds.config_hash, "num_samples", expected)


def render_shards(config: dict, out: Path, shard_list: list[int], progress: bool = True,
                  position: int = 0) -> dict:
    """Render the listed shards in this process (one Blender session); returns stage timings."""
    from tqdm import tqdm

    from blender_addon.renderer import BlenderRenderer

    ds = SyntheticDataset(config)
    out = Path(out)
    todo = [k for k in shard_list if not shard_is_complete(out / spec.SHARD_DIR / spec.shard_name(k), ds, k)]
    timings: dict = defaultdict(float)
    timings["skipped_shards"] = len(shard_list) - len(todo)
    if not todo:
        return dict(timings)
    total = sum(len(plan.shard_indices(config, len(ds.objects), k)) for k in todo)
    bar = tqdm(total=total, unit="crop", desc=f"worker {position}" if position else "rendering", position=position,
               disable=not progress, dynamic_ncols=True, file=sys.stderr)
    renderer = BlenderRenderer.shared(threads=config["render"]["threads"])
    for k in todo:
        samples = []
        for index in plan.shard_indices(config, len(ds.objects), k):
            samples.append(render_sample(ds, renderer, index, timings))
            bar.update(1)
        t = time.perf_counter()
        spec.write_shard(out / spec.SHARD_DIR / spec.shard_name(k), samples, ds.shard_attrs(k), *ds.crop_size)
        timings["write"] += time.perf_counter() - t
        timings["samples"] += len(samples)
    bar.close()
    return dict(timings)


def write_manifest(out: Path, ds: SyntheticDataset) -> dict:
    """Manifest of every complete shard under ``out`` (sha256, sample and split counts)."""
    paths = [Path(out) / spec.SHARD_DIR / spec.shard_name(k) for k in range(ds.num_shards)]
    entries = [spec.manifest_entry(p) for k, p in enumerate(paths) if shard_is_complete(p, ds, k)]
    manifest = {
        "spec_version": spec.SPEC_VERSION, "source": "synthetic", "name": ds.config["name"],
        "config": ds.config, "config_hash": ds.config_hash, "tool_version": __version__,
        "object_names": [o.name for o in ds.objects],
        "objects": [{"name": o.name, "mesh": str(o.mesh_path), "watertight": o.watertight} for o in ds.objects],
        "crop_width": ds.crop_size[0], "crop_height": ds.crop_size[1],
        "planned_shards": ds.num_shards, "planned_samples": ds.num_samples,
        "complete": len(entries) == ds.num_shards,
        "num_samples": sum(e["num_samples"] for e in entries),
        "shards": entries,
    }
    spec.write_json_atomic(Path(out) / spec.MANIFEST, manifest)
    return manifest


def _finish(out: Path, ds: SyntheticDataset, timings: dict, wall: float) -> dict:
    """Write the manifest and return the run report (local and SLURM runs alike)."""
    manifest = write_manifest(out, ds)
    n = timings.get("samples", 0)
    return {"out": str(out), "samples_rendered": int(n), "wall_s": wall, "crops_per_s": n / wall if n else 0.0,
            "timings_s": dict(timings), "complete": manifest["complete"], "num_samples": manifest["num_samples"]}


def _worker_init() -> None:
    import os
    import threading

    from tqdm import tqdm

    # A spawned worker inherits the parent's sys.path; if the parent had imported bpy, that path starts with
    # Blender's own script folders, whose pure-Python "bpy" would shadow the real module.
    sys.path[:] = [p for p in sys.path if f"{os.sep}bpy{os.sep}" not in p]

    # tqdm's default lock is a multiprocessing RLock made in every spawned worker, which the parent's resource
    # tracker then reports as leaked semaphores; the bars of one worker only need a thread lock.
    tqdm.set_lock(threading.RLock())


def _worker(args):
    config, out, shard_list, position, progress = args
    return render_shards(config, out, shard_list, progress=progress, position=position)


def run(config: dict, out: Path, shards: list[int] | None = None, workers: int = 1, progress: bool = True) -> dict:
    """Render (the listed or all) shards of ``config`` into ``out`` and write the manifest; returns a report."""
    out = Path(out)
    ds = SyntheticDataset(config)
    shard_list = list(range(ds.num_shards)) if shards is None else list(shards)
    bad = [k for k in shard_list if not 0 <= k < ds.num_shards]
    if bad:
        raise ConfigError(f"--shards {bad}: this config has shards 0..{ds.num_shards - 1}")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if workers <= 1:
        timings = render_shards(config, out, shard_list, progress)
    else:
        # One Blender session per process; spawn, since bpy's state must not be forked.
        chunks = [shard_list[i::workers] for i in range(workers)]
        threads = max(1, (mp.cpu_count() // workers))
        cfg = {**config, "render": {**config["render"], "threads": config["render"]["threads"] or threads}}
        with mp.get_context("spawn").Pool(workers, initializer=_worker_init) as pool:
            parts = pool.map(_worker, [(cfg, out, c, i, progress) for i, c in enumerate(chunks) if c])
        timings = defaultdict(float)
        for part in parts:
            for k, v in part.items():
                timings[k] += v
    return _finish(out, ds, timings, time.perf_counter() - t0)


def run_on_slurm(config: dict, out: Path, shards: list[int] | None = None, tasks: int = 4,
                 partition: str | None = None, cpus_per_task: int | None = None, timeout_min: int = 240,
                 mem_gb: float | None = None) -> dict:
    """Render the shards as a SLURM array job (one Blender session per task), wait, then write the manifest.

    Task ``i`` renders shards ``i, i + tasks, ...``; each shard is atomic, so a failed or preempted task is
    simply resubmitted by running the same command again (complete shards are skipped). Job logs go to
    ``out/slurm/``.
    """
    import submitit

    out = Path(out)
    ds = SyntheticDataset(config)
    shard_list = list(range(ds.num_shards)) if shards is None else list(shards)
    pending = [k for k in shard_list if not shard_is_complete(out / spec.SHARD_DIR / spec.shard_name(k), ds, k)]
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    timings: dict = defaultdict(float)
    if pending:
        tasks = max(1, min(tasks, len(pending)))
        chunks = [pending[i::tasks] for i in range(tasks)]
        executor = submitit.AutoExecutor(folder=out / "slurm", cluster="slurm")
        params = {"slurm_array_parallelism": tasks, "timeout_min": timeout_min, "name": f"xsection-{config['name']}"}
        if partition:
            params["slurm_partition"] = partition
        if cpus_per_task:
            params["cpus_per_task"] = cpus_per_task
        if mem_gb:
            params["mem_gb"] = mem_gb
        executor.update_parameters(**params)
        cfg = {**config, "render": {**config["render"], "threads": config["render"]["threads"] or cpus_per_task}}
        jobs = executor.map_array(render_shards, [cfg] * tasks, [out] * tasks, chunks, [False] * tasks)
        print(f"submitted SLURM array job {jobs[0].job_id.split('_')[0]} ({tasks} tasks, {len(pending)} shards); "
              f"logs in {out / 'slurm'}", file=sys.stderr)
        failures = []
        for job in jobs:
            try:
                for k, v in job.result().items():
                    timings[k] += v
            except Exception as exc:  # submitit re-raises the task's exception with its log path
                failures.append(f"task {job.job_id}: {exc}")
        if failures:
            write_manifest(out, ds)
            raise RuntimeError("SLURM tasks failed (complete shards are kept; rerun to finish):\n" + "\n".join(failures))
    return _finish(out, ds, timings, time.perf_counter() - t0)


def cli_add_arguments(p) -> None:
    p.add_argument("--config", help="YAML or JSON config (dataset_spec/config.schema.json); "
                                    "default: the embedded default objects and backgrounds")
    p.add_argument("--out", required=True, help="dataset folder (created; complete shards are kept on rerun)")
    p.add_argument("--shards", type=int, nargs="+", help="render only these shard indices")
    p.add_argument("--views-per-object", type=int, help="override views_per_object")
    p.add_argument("--samples-per-shard", type=int, help="override samples_per_shard")
    p.add_argument("--samples", type=int, help="override render.samples (RGB samples per pixel)")
    p.add_argument("--region", choices=["crop", "full"], help="render only the crop region (default) or the full frame")
    p.add_argument("--workers", type=int, default=1, help="parallel Blender processes (default 1)")
    p.add_argument("--preview", action="store_true", help="write previews/contact_sheet.png and stats afterwards")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    slurm = p.add_argument_group("cluster (SLURM, through submitit)")
    slurm.add_argument("--slurm", action="store_true", help="render as a SLURM array job and wait for it")
    slurm.add_argument("--slurm-tasks", type=int, default=4, help="array tasks (default 4)")
    slurm.add_argument("--slurm-partition", help="partition (default: the cluster's default)")
    slurm.add_argument("--slurm-cpus", type=int, help="CPUs per task (also Cycles' thread count)")
    slurm.add_argument("--slurm-timeout-min", type=int, default=240, help="time limit per task in minutes")
    slurm.add_argument("--slurm-mem-gb", type=float, help="memory per task")


def config_from_args(args) -> dict:
    overrides: dict = {}
    if args.views_per_object:
        overrides["views_per_object"] = args.views_per_object
    if args.samples_per_shard:
        overrides["samples_per_shard"] = args.samples_per_shard
    if args.samples or args.region:
        overrides["render"] = {k: v for k, v in (("samples", args.samples), ("region", args.region)) if v}
    return load_config(args.config, overrides)


def cli_run(args) -> int:
    config = config_from_args(args)
    if args.slurm:
        report = run_on_slurm(config, Path(args.out), args.shards, args.slurm_tasks, args.slurm_partition,
                              args.slurm_cpus, args.slurm_timeout_min, args.slurm_mem_gb)
    else:
        report = run(config, Path(args.out), args.shards, args.workers, progress=not args.quiet)
    t = report["timings_s"]
    stages = {k: v for k, v in t.items() if k not in ("samples", "skipped_shards")}
    busy = sum(stages.values()) or 1.0
    print(f"{report['out']}: {report['num_samples']} samples in the manifest"
          f"{'' if report['complete'] else ' (incomplete: some shards not rendered yet)'}; rendered "
          f"{report['samples_rendered']} in {report['wall_s']:.1f} s ({report['crops_per_s']:.2f} crops/s)")
    if report["samples_rendered"]:
        print("time per stage: " + ", ".join(f"{k} {100 * v / busy:.0f}%" for k, v in sorted(stages.items())))
    if args.preview:
        from .dataset_preview import write_preview

        for path in write_preview(Path(args.out)):
            print(f"wrote {path}")
    return 0

