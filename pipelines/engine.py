"""The shard engine: one runner for every dataset pipeline, in one process, in ``--workers`` processes or as a
SLURM array job.

A pipeline describes its dataset as a :class:`ShardJob` (which shards exist, the items of a shard, how to
render one item into samples, its shard attributes and manifest fields); the engine does the rest: skipping
complete shards, one Blender session per process (handed in, or opened here), atomic shard writes, the
manifest and the run report. Jobs travel to worker processes and SLURM tasks as a picklable **factory** (a
``functools.partial`` of the pipeline's job class and its plain-data config), so every process rebuilds the
same job and shard ``k`` comes out identical wherever it is rendered.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import sys
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence

from xsection_toolkit import __version__
from xsection_toolkit.dataset_spec import shards as spec

#: The shard attribute that counts the items a shard was rendered from (samples or frames).
COUNT_ATTR = "num_items"


class ShardJob(Protocol):
    """What the engine needs of a dataset pipeline."""

    source: str  # the manifest's and the shards' "source": "synthetic" or "real"
    config_hash: str  # sha256 of everything that changes the output
    crop_size: tuple[int, int]  # (width, height) of the crops
    threads: int | None  # Cycles threads per process (None: the engine decides)
    device: str  # Cycles device: auto | cpu | cuda | optix (blender_addon.compat.select_device)

    @property
    def num_shards(self) -> int: ...

    def shard_items(self, shard: int) -> Sequence[Any]:
        """The items (sample indices, frames, ...) that shard ``shard`` is rendered from, in order."""

    def render_item(self, renderer, item: Any, stats: dict) -> list[dict]:
        """The samples (dicts with every field of the shard spec) of one item; adds timings and counts to ``stats``."""

    def shard_attrs(self, shard: int) -> dict:
        """Pipeline-specific file attributes of a shard (the engine adds source, hashes, versions, counts)."""

    def manifest_extras(self, out: Path, entries: list[dict]) -> dict:
        """Pipeline-specific manifest fields (the engine writes the common ones)."""


JobFactory = Callable[[], ShardJob]


def shard_path(out: Path, shard: int) -> Path:
    return Path(out) / spec.SHARD_DIR / spec.shard_name(shard)


def shard_is_complete(job: ShardJob, out: Path, shard: int) -> bool:
    """A shard under its final name, of this job's config, with all of its planned items."""
    return spec.shard_is_current(shard_path(out, shard), job.config_hash, COUNT_ATTR, len(job.shard_items(shard)))


def pending_shards(job: ShardJob, out: Path, shards: Sequence[int] | None = None) -> list[int]:
    """The listed (default: all) shards that are not complete yet; raises ``ValueError`` for unknown indices."""
    shard_list = list(range(job.num_shards)) if shards is None else list(shards)
    bad = [k for k in shard_list if not 0 <= k < job.num_shards]
    if bad:
        raise ValueError(f"--shards {bad}: this dataset has shards 0..{job.num_shards - 1}")
    return [k for k in shard_list if not shard_is_complete(job, out, k)]


def render_shards(factory: JobFactory, out: Path, shards: Sequence[int], renderer=None, threads: int | None = None,
                  progress: bool = True, position: int = 0) -> dict:
    """Render the listed shards that are not complete, in this process; returns the stage timings and counts.

    ``renderer``: an open :class:`~xsection_toolkit.blender_addon.renderer.BlenderRenderer`; if None, one is
    opened for the call (with ``threads``, else the job's) and closed afterwards.
    """
    from tqdm import tqdm

    job = factory()
    out = Path(out)
    todo = [k for k in shards if not shard_is_complete(job, out, k)]
    stats: dict = defaultdict(float)
    stats["skipped_shards"] = len(shards) - len(todo)
    if not todo:
        return dict(stats)
    from xsection_toolkit.blender_addon.renderer import session

    with session(renderer, threads or job.threads, job.device) as renderer:
        bar = tqdm(total=sum(len(job.shard_items(k)) for k in todo), unit="item",
                   desc=f"worker {position}" if position else "rendering", position=position, disable=not progress,
                   dynamic_ncols=True, file=sys.stderr)
        for k in todo:
            samples: list[dict] = []
            items = job.shard_items(k)
            for item in items:
                samples.extend(job.render_item(renderer, item, stats))
                stats["items"] += 1
                bar.update(1)
            t = time.perf_counter()
            attrs = {**job.shard_attrs(k), "source": job.source, "config_hash": job.config_hash,
                     "tool_version": __version__, "blender_version": renderer.blender_version,
                     "render_device": json.dumps(renderer.render_device),
                     "shard_index": k, COUNT_ATTR: len(items)}
            spec.write_shard(shard_path(out, k), samples, attrs, *job.crop_size)
            stats["write"] += time.perf_counter() - t
            stats["samples"] += len(samples)
        bar.close()
    return dict(stats)


def write_manifest(job: ShardJob, out: Path) -> dict:
    """The manifest of every complete shard under ``out``, written atomically; returns it."""
    out = Path(out)
    entries = [spec.manifest_entry(shard_path(out, k)) for k in range(job.num_shards) if shard_is_complete(job, out, k)]
    devices = sorted({json.dumps(e["render_device"], sort_keys=True) for e in entries if "render_device" in e})
    manifest = {
        "spec_version": spec.SPEC_VERSION, "source": job.source, "config_hash": job.config_hash,
        "tool_version": __version__, "crop_width": job.crop_size[0], "crop_height": job.crop_size[1],
        "planned_shards": job.num_shards, "complete": len(entries) == job.num_shards,
        "num_samples": sum(e["num_samples"] for e in entries), "shards": entries,
        "render_devices": [json.loads(d) for d in devices],
        **job.manifest_extras(out, entries),
    }
    spec.write_json_atomic(out / spec.MANIFEST, manifest)
    return manifest


def _report(job: ShardJob, out: Path, stats: dict, wall: float) -> dict:
    """Write the manifest and return the run report (local and SLURM runs alike)."""
    manifest = write_manifest(job, out)
    n = int(stats.get("samples", 0))
    return {"out": str(out), "samples_rendered": n, "items_rendered": int(stats.get("items", 0)), "wall_s": wall,
            "crops_per_s": n / wall if n else 0.0, "stats": dict(stats), "complete": manifest["complete"],
            "num_samples": manifest["num_samples"], "manifest": manifest}


def _add(total: dict, part: dict) -> None:
    for k, v in part.items():
        total[k] += v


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


def _worker(args) -> dict:
    factory, out, shards, threads, position, progress = args
    return render_shards(factory, out, shards, threads=threads, progress=progress, position=position)


def run(factory: JobFactory, out: Path, shards: Sequence[int] | None = None, workers: int = 1,
        progress: bool = True, renderer=None) -> dict:
    """Render the listed (default: all) shards into ``out`` and write the manifest; returns the run report.

    ``workers > 1`` renders in that many spawned processes (one Blender session each; bpy's state must not be
    forked), with the CPUs shared out between them unless the job fixes its threads. ``renderer`` serves a
    one-process run (for example a session the caller keeps warm).
    """
    out = Path(out)
    job = factory()
    todo = pending_shards(job, out, shards)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    stats: dict = defaultdict(float)
    if workers <= 1 or len(todo) <= 1:
        _add(stats, render_shards(factory, out, todo, renderer=renderer, progress=progress))
    else:
        workers = min(workers, len(todo))
        threads = job.threads or max(1, mp.cpu_count() // workers)
        chunks = [todo[i::workers] for i in range(workers)]
        with mp.get_context("spawn").Pool(workers, initializer=_worker_init) as pool:
            for part in pool.map(_worker, [(factory, out, c, threads, i, progress) for i, c in enumerate(chunks)]):
                _add(stats, part)
    return _report(job, out, stats, time.perf_counter() - t0)


@dataclass
class SlurmOptions:
    """Resources of a SLURM array job; ``cpus_per_task`` is also Cycles' thread count."""

    tasks: int = 4
    partition: str | None = None
    cpus_per_task: int | None = None
    timeout_min: int = 240
    mem_gb: float | None = None


def _slurm_task(factory: JobFactory, out: Path, shards: list[int], threads: int | None) -> dict:
    return render_shards(factory, out, shards, threads=threads, progress=False)


def run_on_slurm(factory: JobFactory, out: Path, shards: Sequence[int] | None = None,
                 options: SlurmOptions | None = None, name: str = "xsection") -> dict:
    """Render the shards as a SLURM array job (one Blender session per task), wait, then write the manifest.

    Task ``i`` renders pending shards ``i, i + tasks, ...``; each shard is atomic, so a failed or preempted
    task is finished by running the same command again (complete shards are skipped). Job logs go to
    ``out/slurm/``.
    """
    import submitit

    options = options or SlurmOptions()
    out = Path(out)
    job = factory()
    todo = pending_shards(job, out, shards)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    stats: dict = defaultdict(float)
    if todo:
        tasks = max(1, min(options.tasks, len(todo)))
        chunks = [todo[i::tasks] for i in range(tasks)]
        executor = submitit.AutoExecutor(folder=out / "slurm", cluster="slurm")
        params: dict = {"slurm_array_parallelism": tasks, "timeout_min": options.timeout_min, "name": name}
        if options.partition:
            params["slurm_partition"] = options.partition
        if options.cpus_per_task:
            params["cpus_per_task"] = options.cpus_per_task
        if options.mem_gb:
            params["mem_gb"] = options.mem_gb
        executor.update_parameters(**params)
        threads = job.threads or options.cpus_per_task
        jobs = executor.map_array(_slurm_task, [factory] * tasks, [out] * tasks, chunks, [threads] * tasks)
        print(f"submitted SLURM array job {jobs[0].job_id.split('_')[0]} ({tasks} tasks, {len(todo)} shards); "
              f"logs in {out / 'slurm'}", file=sys.stderr)
        failures = []
        for j in jobs:
            try:
                _add(stats, j.result())
            except Exception as exc:  # submitit re-raises the task's exception with its log path
                failures.append(f"task {j.job_id}: {exc}")
        if failures:
            write_manifest(job, out)
            raise RuntimeError("SLURM tasks failed (complete shards are kept; rerun to finish):\n" + "\n".join(failures))
    return _report(job, out, stats, time.perf_counter() - t0)


def add_run_arguments(p) -> None:
    """The engine's command-line options, shared by every dataset command."""
    p.add_argument("--out", required=True, help="dataset folder (created; complete shards are kept on rerun)")
    p.add_argument("--shards", type=int, nargs="+", help="render only these shard indices")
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


def run_from_args(factory: JobFactory, args, name: str = "xsection", renderer=None) -> dict:
    """Run a job as the engine's command-line options ask (local, ``--workers`` or ``--slurm``)."""
    if args.slurm:
        options = SlurmOptions(args.slurm_tasks, args.slurm_partition, args.slurm_cpus, args.slurm_timeout_min,
                               args.slurm_mem_gb)
        return run_on_slurm(factory, Path(args.out), args.shards, options, name=name)
    return run(factory, Path(args.out), args.shards, args.workers, progress=not args.quiet, renderer=renderer)


def print_preview(out: Path) -> None:
    from .dataset_preview import write_preview

    for path in write_preview(Path(out)):
        print(f"wrote {path}")
