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
import os
import shlex
import subprocess
import sys
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence

from xsection_toolkit import __version__
from xsection_toolkit.dataset_spec import files
from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.pipelines import progress as progress_files
from xsection_toolkit.pipelines.progress import TaskProgress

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
    def num_shards(self) -> int:
        """How many shards the dataset has."""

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
    """``out/shards/shard-<k:05d>.h5``, the final name of shard ``shard``."""
    return Path(out) / spec.SHARD_DIR / spec.shard_name(shard)


def shard_is_complete(job: ShardJob, out: Path, shard: int, verify: bool = True) -> bool:
    """A shard under its final name, of this job's config, that is the shard its name says (its stored index and
    items), with all of its planned items and (``verify``) data that still match the content checksum written
    with them, so a damaged, misplaced or foreign shard is rendered again."""
    return stale_reason(job, out, shard, verify) is None


def stale_reason(job: ShardJob, out: Path, shard: int, verify: bool = True) -> str | None:
    """Why shard ``shard`` under ``out`` is not complete (:func:`shard_is_complete`), None if it is."""
    items = job.shard_items(shard)
    return spec.stale_reason(shard_path(out, shard), job.config_hash, COUNT_ATTR, len(items), verify=verify,
                             index=shard, items=items)


def pending_shards(job: ShardJob, out: Path, shards: Sequence[int] | None = None) -> list[int]:
    """The listed (default: all) shards that are not complete yet; raises ``ValueError`` for unknown indices.

    A shard that exists but is not complete (changed, copied from another shard or another config, cut short)
    is named on stderr with the reason, since rendering it again replaces a file someone may have meant to keep.
    """
    shard_list = list(range(job.num_shards)) if shards is None else list(shards)
    bad = [k for k in shard_list if not 0 <= k < job.num_shards]
    if bad:
        raise ValueError(f"--shards {bad}: this dataset has shards 0..{job.num_shards - 1}")
    todo = []
    for k in shard_list:
        reason = stale_reason(job, out, k)
        if reason is None:
            continue
        if reason != spec.MISSING:
            print(f"{shard_path(out, k)}: {reason}: rendering it again", file=sys.stderr)
        todo.append(k)
    return todo


def check_existing_manifest(job: ShardJob, out: Path) -> None:
    """Refuse to run into ``out`` when its manifest lists a file outside the shard folder or is the manifest of
    another config; raises :class:`~xsection_toolkit.dataset_spec.shards.SpecError` naming the entry.

    A manifest that cannot be parsed is left to be rewritten (an older writer, or a run cut short before the
    atomic manifest write existed); one that parses says what the folder holds, and rendering another config over
    it would silently replace a finished dataset.
    """
    path = Path(out) / spec.MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError):
        return
    if not isinstance(manifest, dict):
        return
    entries = manifest.get("shards") if isinstance(manifest.get("shards"), list) else []
    for i, entry in enumerate(entries):
        if isinstance(entry, dict) and "file" in entry:
            spec.check_entry_file(path, i, entry["file"])
    theirs = manifest.get("config_hash")
    if theirs is not None and theirs != job.config_hash:
        first = f"shards[0] {entries[0].get('file')!r}" if entries and isinstance(entries[0], dict) else "no shards"
        raise spec.SpecError(f"{path}: config_hash {str(theirs)[:12]}... is not this run's {job.config_hash[:12]}...: "
                             f"the folder holds a dataset of another config ({len(entries)} shards, {first}); "
                             f"render into another --out, or delete {path} to replace that dataset")


def render_shards(factory: JobFactory, out: Path, shards: Sequence[int], renderer=None, threads: int | None = None,
                  progress: bool = True, position: int = 0, task: str | None = None) -> dict:
    """Render the listed shards that are not complete, in this process; returns the stage timings and counts.

    ``renderer``: an open :class:`~xsection_toolkit.blender_addon.renderer.BlenderRenderer`; if None, one is
    opened for the call (with ``threads``, else the job's) and closed afterwards. ``task``: the name of this
    process's progress file (``out/progress/<task>.json``, see :mod:`.progress`); None writes none.
    """
    job = factory()
    out = Path(out)
    todo = [k for k in shards if not shard_is_complete(job, out, k)]
    stats: dict = defaultdict(float)
    stats["skipped_shards"] = len(shards) - len(todo)
    total_items = sum(len(job.shard_items(k)) for k in todo)
    tracker = TaskProgress(out, task, total_items, todo) if task else None
    if not todo:
        if tracker:
            tracker.finish()
        return dict(stats)
    try:
        stats.update(_render_todo(job, out, todo, renderer, threads, progress, position, total_items, tracker))
    except BaseException as exc:
        if tracker:
            tracker.fail(exc)
        raise
    if tracker:
        tracker.finish()
    return dict(stats)


def _render_todo(job: ShardJob, out: Path, todo: list[int], renderer, threads: int | None, progress: bool,
                 position: int, total_items: int, tracker: TaskProgress | None) -> dict:
    from tqdm import tqdm

    from xsection_toolkit.blender_addon.renderer import session

    stats: dict = defaultdict(float)
    with session(renderer, threads or job.threads, job.device) as renderer:
        bar = tqdm(total=total_items, unit="item",
                   desc=f"worker {position}" if position else "rendering", position=position, disable=not progress,
                   dynamic_ncols=True, file=sys.stderr)
        if tracker:
            tracker.begin_items()
        for k in todo:
            samples: list[dict] = []
            items = job.shard_items(k)
            for item in items:
                new = job.render_item(renderer, item, stats)
                samples.extend(new)
                stats["items"] += 1
                bar.update(1)
                if tracker:
                    tracker.advance(1, len(new))
            t = time.perf_counter()
            attrs = {**job.shard_attrs(k), "source": job.source, "config_hash": job.config_hash,
                     "tool_version": __version__, "blender_version": renderer.blender_version,
                     "render_device": json.dumps(renderer.render_device),
                     "shard_index": k, COUNT_ATTR: len(items), "items": spec.items_attr(items)}
            spec.write_shard(shard_path(out, k), samples, attrs, *job.crop_size)
            stats["write"] += time.perf_counter() - t
            stats["samples"] += len(samples)
            if tracker:
                tracker.shard_done(k)
        bar.close()
    return dict(stats)


#: The shard attribute holding the warnings (JSON list) seen while rendering it: mesh repairs, renderer notes.
WARNINGS_ATTR = "warnings"


def shard_warnings(out: Path, entries: list[dict]) -> list[str]:
    """The distinct warnings recorded in the listed shards (``WARNINGS_ATTR``), sorted, for the manifest."""
    import json

    import h5py

    seen: set[str] = set()
    for e in entries:
        with h5py.File(Path(out) / spec.SHARD_DIR / e["file"], "r") as h5:
            seen.update(json.loads(h5.attrs.get(WARNINGS_ATTR, "[]")))
    return sorted(seen)


def write_manifest(job: ShardJob, out: Path) -> dict:
    """The manifest of every complete shard under ``out``, written atomically; returns it.

    ``manifest_entry`` verifies each shard's data against its content checksum before taking the file's sha256,
    so the manifest never certifies data the engine did not write.
    """
    out = Path(out)
    entries = [spec.manifest_entry(shard_path(out, k)) for k in range(job.num_shards)
               if shard_is_complete(job, out, k, verify=False)]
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


def _die_with_parent(parent_pid: int) -> None:
    """Have the kernel SIGKILL this process when its parent dies (Linux ``PR_SET_PDEATHSIG``), so a killed or
    cancelled run leaves no worker rendering and writing shards; exit now if the parent is already gone."""
    import ctypes
    import os
    import signal

    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            PR_SET_PDEATHSIG = 1
            libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):  # no prctl: the parent check below still runs once
            pass
    if os.getppid() != parent_pid:  # the parent died before the signal was armed
        os._exit(1)


def sweep_stale_temporaries(out: Path) -> list[Path]:
    """Remove the temporary files (``*.tmp-<pid>...``) under ``out`` and ``out/shards`` whose writing process is
    gone (:func:`xsection_toolkit.dataset_spec.files.is_stale_temporary`); returns the removed paths."""
    removed = []
    for folder in (Path(out), Path(out) / spec.SHARD_DIR):
        if not folder.is_dir():
            continue
        for path in folder.glob(f"*{files.TMP_MARKER}*"):
            if files.is_stale_temporary(path):
                path.unlink(missing_ok=True)
                removed.append(path)
    return removed


def _worker_init(parent_pid: int) -> None:
    import os
    import threading

    from tqdm import tqdm

    _die_with_parent(parent_pid)

    # A spawned worker inherits the parent's sys.path; if the parent had imported bpy, that path starts with
    # Blender's own script folders, whose pure-Python "bpy" would shadow the real module.
    sys.path[:] = [p for p in sys.path if f"{os.sep}bpy{os.sep}" not in p]

    # tqdm's default lock is a multiprocessing RLock made in every spawned worker, which the parent's resource
    # tracker then reports as leaked semaphores; the bars of one worker only need a thread lock.
    tqdm.set_lock(threading.RLock())


def _worker(args) -> dict:
    factory, out, shards, threads, position, progress = args
    return render_shards(factory, out, shards, threads=threads, progress=progress, position=position,
                         task=f"worker-{position}")


def run(factory: JobFactory, out: Path, shards: Sequence[int] | None = None, workers: int = 1,
        progress: bool = True, renderer=None) -> dict:
    """Render the listed (default: all) shards into ``out`` and write the manifest; returns the run report.

    ``workers > 1`` renders in that many spawned processes (one Blender session each; bpy's state must not be
    forked), with the CPUs shared out between them unless the job fixes its threads. ``renderer`` serves a
    one-process run (for example a session the caller keeps warm).
    """
    out = Path(out)
    job = factory()
    check_existing_manifest(job, out)
    todo = pending_shards(job, out, shards)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    stats: dict = defaultdict(float)
    stats["stale_temporaries_removed"] = len(sweep_stale_temporaries(out))
    progress_files.clear(out)
    with progress_files.Monitor(out, _count_items(job, todo), bar=progress):
        if workers <= 1 or len(todo) <= 1:
            _add(stats, render_shards(factory, out, todo, renderer=renderer, progress=False, task="local"))
        else:
            for part in _run_pool(factory, out, todo, min(workers, len(todo)), job.threads):
                _add(stats, part)
    return _report(job, out, stats, time.perf_counter() - t0)


def _count_items(job: ShardJob, shards: Sequence[int]) -> int:
    return sum(len(job.shard_items(k)) for k in shards)


def _run_pool(factory: JobFactory, out: Path, todo: list[int], workers: int, threads: int | None) -> list[dict]:
    """Render ``todo`` in ``workers`` spawned processes; each writes its progress file, none draws a bar (the
    caller's :class:`~.progress.Monitor` draws the one total bar)."""
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    threads = threads or max(1, mp.cpu_count() // workers)
    chunks = [todo[i::workers] for i in range(workers)]
    # An executor, not multiprocessing.Pool: a Pool replaces a worker that died (a crash, the OOM killer) and
    # waits forever for its lost task; the executor notices the death and fails the run.
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                             initargs=(os.getpid(),)) as pool:
        try:
            return list(pool.map(_worker, [(factory, out, c, threads, i, False) for i, c in enumerate(chunks)]))
        except BrokenProcessPool as exc:
            left = pending_shards(factory(), out, todo)
            raise WorkerDiedError(f"a --workers process died while rendering ({exc}); shards not written: {left}; "
                                  f"complete shards are kept: rerun the same command to finish") from None


class WorkerDiedError(RuntimeError):
    """A ``--workers`` process ended without finishing its shards (killed or crashed)."""


@dataclass
class SlurmOptions:
    """Resources of a SLURM array job; ``cpus_per_task`` is also Cycles' thread count."""

    tasks: int = 4
    partition: str | None = None
    cpus_per_task: int | None = None
    timeout_min: int = 240
    mem_gb: float | None = None


def _slurm_task(factory: JobFactory, out: Path, shards: list[int], threads: int | None, task: str | None = None) -> dict:
    return render_shards(factory, out, shards, threads=threads, progress=False, task=task)


class SlurmRunError(RuntimeError):
    """Some array tasks of a SLURM run ended without finishing their shards; the message says which and how
    to finish them."""


def run_on_slurm(factory: JobFactory, out: Path, shards: Sequence[int] | None = None,
                 options: SlurmOptions | None = None, name: str = "xsection", progress: bool = True,
                 command: str | None = None) -> dict:
    """Render the shards as a SLURM array job (one Blender session per task), wait, then write the manifest.

    Task ``i`` renders pending shards ``i, i + tasks, ...``; each shard is atomic, so a failed or preempted
    task is finished by running the same command again (complete shards are skipped). Job logs go to
    ``out/slurm/``. The wait shows the total progress of all tasks (their progress files) and ends when every
    task has ended, with or without job accounting on the cluster (:func:`wait_for_slurm_tasks`); if any
    task ended without its result, :class:`SlurmRunError` names the tasks, the missing shards and
    ``command`` (default: this process's command line), which finishes them.
    """
    import submitit

    options = options or SlurmOptions()
    out = Path(out)
    job = factory()
    check_existing_manifest(job, out)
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
        progress_files.clear(out)
        jobs = executor.map_array(_slurm_task, [factory] * tasks, [out] * tasks, chunks, [threads] * tasks,
                                  [f"task-{i}" for i in range(tasks)])
        array_id = jobs[0].job_id.split("_")[0]
        print(f"submitted SLURM array job {array_id} ({tasks} tasks, {len(todo)} shards); "
              f"logs in {out / 'slurm'}", file=sys.stderr)
        with progress_files.Monitor(out, _count_items(job, todo), bar=progress, desc=f"SLURM {array_id}"):
            outcomes = wait_for_slurm_tasks(jobs)
        failures = {}
        for task_id, (outcome, value) in outcomes.items():
            if outcome == "success":
                _add(stats, value)
            else:
                failures[task_id] = value
        if failures:
            write_manifest(job, out)
            raise SlurmRunError(slurm_failure_message(array_id, failures, pending_shards(job, out, todo),
                                                      command or shlex.join(["xsection", *sys.argv[1:]])))
    return _report(job, out, stats, time.perf_counter() - t0)


def _bounded(cmd: list[str], timeout_s: float) -> subprocess.CompletedProcess | None:
    """Run a cluster query with a time limit; None if it did not answer (not installed, hung, killed)."""
    try:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False)
    except (subprocess.TimeoutExpired, OSError):
        return None


def slurm_queued_tasks(array_id: str, timeout_s: float = 15.0) -> set[str] | None:
    """The ``<array>_<task>`` ids still in the queue (pending, running, completing); None if squeue did not
    answer. A job the controller has already forgotten ("Invalid job id") has no task in the queue."""
    r = _bounded(["squeue", "--noheader", "--array", "--jobs", array_id, "--format", "%i"], timeout_s)
    if r is None:
        return None
    if r.returncode != 0:
        return set() if "invalid job id" in r.stderr.lower() else None
    return {line.strip() for line in r.stdout.splitlines() if line.strip()}


def slurm_task_states(array_id: str, timeout_s: float = 15.0) -> dict[str, str]:
    """``<array>_<task>`` -> state from the accounting database (``sacct``); empty where the cluster keeps no
    accounting or sacct does not answer."""
    r = _bounded(["sacct", "--noheader", "--parsable2", "--allocations", "--jobs", array_id,
                  "--format", "JobID,State"], timeout_s)
    if r is None or r.returncode != 0:
        return {}
    states = {}
    for line in r.stdout.splitlines():
        task_id, _, state = line.partition("|")
        if "[" not in task_id and state:
            states[task_id.strip()] = state.strip()
    return states


def _read_result(path: Path) -> tuple[str, Any] | None:
    """The ``(outcome, value)`` result submitit wrote for a task, or None while it does not exist or is half-written."""
    import pickle

    try:
        with open(path, "rb") as fh:
            return pickle.load(fh)
    except (OSError, EOFError, pickle.UnpicklingError):
        return None


def _log_tail(path: Path) -> str:
    try:
        lines = [ln for ln in Path(path).read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return lines[-1].strip() if lines else ""


def wait_for_slurm_tasks(jobs: Sequence, poll_s: float = 2.0, query_timeout_s: float = 15.0,
                         grace_s: float = 10.0) -> dict[str, tuple[str, Any]]:
    """Wait until every submitit array task has ended; returns ``task id -> (outcome, value)``.

    ``outcome`` is ``"success"`` (value: the task's return value), ``"error"`` (value: what the task raised)
    or ``"ended"`` (value: how it ended, for a task that left the queue without a result: killed, cancelled,
    out of memory or time). A task has ended when submitit's result file exists, or when it has been gone
    from ``squeue`` for ``grace_s`` without one; ``sacct`` supplies the state where the cluster keeps
    accounting. Every query has a time limit, so no query and no lost task can make this wait forever.
    """
    array_id = jobs[0].job_id.split("_")[0]
    waiting = {j.job_id: j for j in jobs}
    outcomes: dict[str, tuple[str, Any]] = {}
    gone_since: dict[str, float] = {}
    while waiting:
        queued = slurm_queued_tasks(array_id, query_timeout_s)
        states: dict[str, str] | None = None
        for task_id, j in list(waiting.items()):
            result = _read_result(j.paths.result_pickle)
            if result is not None:
                outcome, value = result
                outcomes[task_id] = (outcome, value if outcome == "success" else
                                     f"raised {str(value).strip().splitlines()[-1] if str(value).strip() else value}"
                                     f" (log: {j.paths.stderr})")
                del waiting[task_id]
                continue
            if queued is None or task_id in queued:
                gone_since.pop(task_id, None)
                continue
            if time.monotonic() - gone_since.setdefault(task_id, time.monotonic()) < grace_s:
                continue  # submitit writes the result just before the task leaves the queue
            states = slurm_task_states(array_id, query_timeout_s) if states is None else states
            state = states.get(task_id)
            how = (f"ended {state} without a result" if state else
                   "left the queue without a result (killed, cancelled or out of time or memory; this cluster "
                   "keeps no job accounting to say which)")
            last = _log_tail(j.paths.stderr)
            outcomes[task_id] = ("ended", f"{how} (log: {j.paths.stderr}{'; last line: ' + last if last else ''})")
            del waiting[task_id]
        if waiting:
            time.sleep(poll_s)
    return outcomes


def slurm_failure_message(array_id: str, failures: dict[str, str], missing: Sequence[int], command: str) -> str:
    """The message of :class:`SlurmRunError`: the tasks and why, the shards missing, the command to finish."""
    lines = [f"SLURM array job {array_id}: {len(failures)} task(s) did not finish:"]
    lines += [f"  task {task_id}: {why}" for task_id, why in sorted(failures.items())]
    lines.append(f"shards missing: {', '.join(str(k) for k in missing) or 'none'} "
                 f"(complete shards are kept; the manifest lists them)")
    lines.append(f"finish them with the same command: {command}")
    return "\n".join(lines)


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
        try:
            return run_on_slurm(factory, Path(args.out), args.shards, options, name=name, progress=not args.quiet)
        except (SlurmRunError, spec.SpecError) as exc:
            raise SystemExit(f"error: {exc}") from None
    try:
        return run(factory, Path(args.out), args.shards, args.workers, progress=not args.quiet, renderer=renderer)
    except (WorkerDiedError, spec.SpecError) as exc:
        raise SystemExit(f"error: {exc}") from None


def print_preview(out: Path) -> None:
    """Write the dataset's contact sheet and statistics and print their paths."""
    from xsection_toolkit.pipelines.dataset_preview import write_preview

    for path in write_preview(Path(out)):
        print(f"wrote {path}")
