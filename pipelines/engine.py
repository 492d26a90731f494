"""The shard engine: one runner for every dataset pipeline, in one process, in ``--workers`` processes or as a
SLURM array job.

A pipeline describes its dataset as a :class:`ShardJob` (which shards exist, the items of a shard, how to
render one item into samples, its shard attributes and manifest fields); the engine does the rest: skipping
complete shards, one Blender session per process (handed in, or opened here), atomic shard writes, the
manifest and the run report. Jobs travel to worker processes and SLURM tasks as a picklable **factory** (a
``functools.partial`` of the pipeline's job class and its plain-data config), so every process rebuilds the
same job and shard ``k`` comes out identical wherever it is rendered.

A run holds the output folder's lock (:mod:`.runlock`) from start to end, so a second run on the same folder is
refused. SIGINT and SIGTERM stop a run at the next safe point (:mod:`.interrupts`: after a render, between items,
never inside a shard write): worker processes stop too, a SLURM array is cancelled (or left running with
``--slurm-detach``), complete shards and the manifest of them are kept, and :class:`~.interrupts.Interrupted`
carries the message of what was left for the CLI, which exits with status 130 or 143.
"""

from __future__ import annotations

import contextlib
import errno
import json
import multiprocessing as mp
import os
import shlex
import shutil
import signal
import sys
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Protocol, Sequence

from xsection_toolkit import __version__
from xsection_toolkit.dataset_spec import files
from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.pipelines import interrupts, runlock, slurm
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
            tracker.finish(stats)
        return dict(stats)
    try:
        with interrupts.deferred(), interrupts.on_hard_stop(lambda: remove_own_temporaries(out)):
            stats.update(_render_todo(job, out, todo, renderer, threads, progress, position, total_items, tracker))
    except BaseException as exc:
        if tracker:
            tracker.fail(str(exc) if isinstance(exc, interrupts.Interrupted) else exc)
        raise
    if tracker:
        tracker.finish(stats)
    return dict(stats)


#: Set in a ``--workers`` process: the parent's request to stop (the signal number, 0 while none).
_STOP_REQUEST = None


def stop_point() -> None:
    """Raise :class:`~.interrupts.Interrupted` if this process, or the parent of a ``--workers`` process, was
    asked to stop; called after every render and between items."""
    interrupts.check()
    if _STOP_REQUEST is not None and _STOP_REQUEST.value:
        raise interrupts.Interrupted(_STOP_REQUEST.value)


class _StoppingRenderer:
    """The renderer handed to a job's ``render_item``, with a :func:`stop_point` after every render: a clutter
    search renders many views per item, and each render is where a signal waits (Cycles swallows it)."""

    def __init__(self, renderer):
        self._renderer = renderer

    def render(self, *args, **kwargs):
        """:meth:`BlenderRenderer.render`, then a stop point."""
        result = self._renderer.render(*args, **kwargs)
        stop_point()
        return result

    def __getattr__(self, name):
        return getattr(self._renderer, name)


class OutputError(RuntimeError):
    """The output folder cannot take the run's files (a file given as the folder, no permission, a read-only or
    full file system); the message names the flag or the path."""


def _write_error(path: Path, exc: OSError) -> OutputError:
    """The message of a failed write of ``path``: which file, why, and that nothing half-written was left."""
    text = str(exc)
    full = exc.errno in (errno.ENOSPC, errno.EDQUOT) or "No space left" in text or "quota" in text.lower()
    why = ("no space left on the device (or the disk quota is used up)" if full else
           (exc.strerror or text.split(":")[0]).strip().rstrip(".").lower())
    return OutputError(f"{path}: could not write it: {why}; its temporary file is removed and complete shards "
                       f"are kept: {'free some space' if full else 'fix the folder'} and rerun the same command")


#: Room kept free beyond a shard's data when checking the space (HDF5's metadata, the file system's blocks).
SPACE_MARGIN_BYTES = 256 << 10


def check_free_space(path: Path, samples: list[dict]) -> None:
    """Refuse (:class:`OutputError`) to write a shard whose uncompressed data would not fit in the free space
    of ``path``'s file system.

    HDF5 does not fail cleanly on a full disk: the write raises, but the half-closed file then fails again on
    every later clean-up and can crash the interpreter at exit; so the space is checked first, for the
    uncompressed size (an upper bound: the compressed shard is smaller).
    """
    import numpy as np

    need = sum(np.asarray(v).nbytes for s in samples for v in s.values() if isinstance(v, np.ndarray))
    need += SPACE_MARGIN_BYTES
    try:
        free = shutil.disk_usage(path.parent).free
    except OSError:
        return
    if free < need:
        raise OutputError(f"{path}: could not write it: no space left on the device ({free / 1e6:.1f} MB free, "
                          f"the shard needs up to {need / 1e6:.1f} MB); no partial shard is left and complete "
                          f"shards are kept: free some space and rerun the same command")


def _render_todo(job: ShardJob, out: Path, todo: list[int], renderer, threads: int | None, progress: bool,
                 position: int, total_items: int, tracker: TaskProgress | None) -> dict:
    from tqdm import tqdm

    from xsection_toolkit.blender_addon.renderer import session

    stats: dict = defaultdict(float)
    own_session = renderer is None
    with session(renderer, threads or job.threads, job.device) as renderer, contextlib.ExitStack() as stack:
        if own_session:  # its temporary folder (in /dev/shm) would outlive a process ended at once
            workdir = renderer.workdir
            stack.enter_context(interrupts.on_hard_stop(lambda: shutil.rmtree(workdir, ignore_errors=True)))
        bar = tqdm(total=total_items, unit="item",
                   desc=f"worker {position}" if position else "rendering", position=position, disable=not progress,
                   dynamic_ncols=True, file=sys.stderr)
        if tracker:
            tracker.begin_items()
        checked = _StoppingRenderer(renderer)
        for k in todo:
            samples: list[dict] = []
            items = job.shard_items(k)
            for item in items:
                stop_point()
                new = job.render_item(checked, item, stats)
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
            check_free_space(shard_path(out, k), samples)
            try:  # a signal now only marks the stop: the shard's samples are all rendered, so it is written
                spec.write_shard(shard_path(out, k), samples, attrs, *job.crop_size)
            except OSError as exc:
                raise _write_error(shard_path(out, k), exc) from None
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
    try:
        spec.write_json_atomic(out / spec.MANIFEST, manifest)
    except OSError as exc:
        raise _write_error(out / spec.MANIFEST, exc) from None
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


def remove_own_temporaries(out: Path) -> None:
    """Remove the temporary files this process is writing under ``out`` (a run that ends at once on a second
    signal; its own temporaries are not stale to :func:`sweep_stale_temporaries` while it runs)."""
    for folder in (Path(out), Path(out) / spec.SHARD_DIR, progress_files.progress_dir(out)):
        for path in folder.glob(f"*{files.TMP_MARKER}{os.getpid()}*"):
            if files.temporary_pid(path) == os.getpid():
                path.unlink(missing_ok=True)


def _worker_init(parent_pid: int, stop_request) -> None:
    import threading

    from tqdm import tqdm

    global _STOP_REQUEST
    _die_with_parent(parent_pid)
    # Started with SIGINT and SIGTERM blocked (the parent's interrupts.blocked()): the handlers go in first, then
    # the signals are taken, so a Ctrl-C during start-up stops this worker quietly instead of with a traceback.
    _STOP_REQUEST = stop_request
    interrupts.install(announce=False, override_ignored=True, defer=True)
    interrupts.unblock()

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


def check_run_options(workers: int = 1, slurm_options: "SlurmOptions | None" = None) -> None:
    """Refuse counts that cannot be run (``--workers 0``, ``--slurm-tasks 0``, ...) instead of clamping them;
    raises ``ValueError`` naming the flag."""
    values = [("--workers", workers)]
    if slurm_options is not None:
        values += [("--slurm-tasks", slurm_options.tasks), ("--slurm-cpus", slurm_options.cpus_per_task),
                   ("--slurm-timeout-min", slurm_options.timeout_min), ("--slurm-mem-gb", slurm_options.mem_gb)]
    for flag, value in values:
        if value is not None and not value > 0:
            raise ValueError(f"{flag} {value}: must be at least 1" if flag != "--slurm-mem-gb" else
                             f"{flag} {value}: must be more than 0")


def prepare_out(out: Path) -> None:
    """Create the output folder; :class:`OutputError` naming ``--out`` for a file, a folder that cannot be
    created, or one this process cannot write into (no permission, a read-only file system)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputError(f"--out {out}: is a file, not a folder; give a folder for the dataset")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise OutputError(f"--out {out}: a part of the path is a file, not a folder") from None
    except OSError as exc:
        raise OutputError(f"--out {out}: cannot create the folder: {(exc.strerror or str(exc)).lower()}") from None
    if not os.access(out, os.W_OK | os.X_OK):
        why = "read-only file system" if _read_only(out) else "permission denied"
        raise OutputError(f"--out {out}: cannot write into the folder: {why}")


def _read_only(path: Path) -> bool:
    try:
        return bool(os.statvfs(path).f_flag & os.ST_RDONLY)
    except OSError:
        return False


def _shard_list(job: ShardJob, shards: Sequence[int] | None) -> list[int]:
    """The shards asked for, checked before anything is created (``ValueError`` naming ``--shards``)."""
    shard_list = list(range(job.num_shards)) if shards is None else list(shards)
    bad = [k for k in shard_list if not 0 <= k < job.num_shards]
    if bad:
        raise ValueError(f"--shards {bad}: this dataset has shards 0..{job.num_shards - 1}")
    return shard_list


def _lock(out: Path, command: str | None = None) -> runlock.OutputLock:
    """Take the output folder's lock (errors name ``--out``)."""
    lock = runlock.OutputLock(out, command)
    try:
        lock.acquire()
    except OSError as exc:
        raise _write_error(lock.path, exc) from None
    return lock


def _interrupted_note(job: ShardJob, out: Path, todo: Sequence[int], extra: str = "") -> str:
    """What an interrupted run leaves: the manifest of its complete shards and the command to finish."""
    try:
        manifest = write_manifest(job, out)
        kept = f"{len(manifest['shards'])} of {job.num_shards} shards complete, in {out / spec.MANIFEST}"
    except (OutputError, OSError) as exc:
        kept = f"the manifest could not be written ({exc})"
    left = pending_shards(job, out, todo)
    return (f"{extra}{kept}; {len(left)} shard(s) not rendered; no partial shard is left; rerun the same command "
            f"to finish: {shlex.join(['xsection', *sys.argv[1:]])}")


def run(factory: JobFactory, out: Path, shards: Sequence[int] | None = None, workers: int = 1,
        progress: bool = True, renderer=None) -> dict:
    """Render the listed (default: all) shards into ``out`` and write the manifest; returns the run report.

    ``workers > 1`` renders in that many spawned processes (one Blender session each; bpy's state must not be
    forked), with the CPUs shared out between them unless the job fixes its threads. ``renderer`` serves a
    one-process run (for example a session the caller keeps warm). The run holds ``out``'s lock
    (:class:`~.runlock.LockedError` if another run does); a signal stops it at the next safe point and raises
    :class:`~.interrupts.Interrupted` saying what was kept.
    """
    check_run_options(workers)
    out = Path(out)
    job = factory()
    shard_list = _shard_list(job, shards)
    prepare_out(out)
    with interrupts.deferred():
        lock = _lock(out)
        try:
            with interrupts.on_hard_stop(lock.release):
                return _run_locked(factory, job, out, shard_list, workers, progress, renderer)
        finally:
            lock.release()


def _run_locked(factory: JobFactory, job: ShardJob, out: Path, shard_list: list[int], workers: int,
                progress: bool, renderer) -> dict:
    check_existing_manifest(job, out)
    todo = pending_shards(job, out, shard_list)
    t0 = time.perf_counter()
    stats: dict = defaultdict(float)
    stats["stale_temporaries_removed"] = len(sweep_stale_temporaries(out))
    progress_files.clear(out)
    try:
        with progress_files.Monitor(out, _count_items(job, todo), bar=progress):
            if workers <= 1 or len(todo) <= 1:
                _add(stats, render_shards(factory, out, todo, renderer=renderer, progress=False, task="local"))
            else:
                for part in _run_pool(factory, out, todo, min(workers, len(todo)), job.threads):
                    _add(stats, part)
        interrupts.check()
    except interrupts.Interrupted as exc:
        sweep_stale_temporaries(out)
        raise interrupts.Interrupted(exc.signum, _interrupted_note(job, out, todo)) from None
    return _report(job, out, stats, time.perf_counter() - t0)


def _count_items(job: ShardJob, shards: Sequence[int]) -> int:
    return sum(len(job.shard_items(k)) for k in shards)


def _kill_workers() -> None:
    """End every worker process at once (a second signal) and wait briefly for them to die."""
    children = mp.active_children()
    # Two SIGTERMs end a worker at once through its own hard stop, which removes its temporaries and Blender's
    # folder; the pause lets the first be taken before the second (signals of one kind do not queue). A worker
    # that is still there a moment later is killed.
    for _ in range(2):
        for p in children:
            with contextlib.suppress(OSError):
                os.kill(p.pid, signal.SIGTERM)
        time.sleep(0.1)
    for p in children:
        p.join(2.0)
        if p.is_alive():
            p.kill()
            p.join(2.0)
    # What interpreter exit would do and os._exit skips: unlink the pool's semaphores (else the resource
    # tracker cleans them up with a warning about leaked semaphores).
    from multiprocessing import util

    util._exit_function()


def _run_pool(factory: JobFactory, out: Path, todo: list[int], workers: int, threads: int | None) -> list[dict]:
    """Render ``todo`` in ``workers`` spawned processes; each writes its progress file, none draws a bar (the
    caller's :class:`~.progress.Monitor` draws the one total bar). A signal to this process is passed on to
    the workers, which stop at their next safe point; a second one kills them."""
    from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor
    from concurrent.futures import wait as wait_futures
    from concurrent.futures.process import BrokenProcessPool

    threads = threads or max(1, mp.cpu_count() // workers)
    chunks = [todo[i::workers] for i in range(workers)]
    ctx = mp.get_context("spawn")
    stop_request = ctx.Value("i", 0, lock=False)  # one writer (this process), an int: no lock needed
    # An executor, not multiprocessing.Pool: a Pool replaces a worker that died (a crash, the OOM killer) and
    # waits forever for its lost task; the executor notices the death and fails the run.
    with interrupts.on_hard_stop(_kill_workers), interrupts.on_hard_stop(lambda: sweep_stale_temporaries(out)):
        pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init,
                                   initargs=(os.getpid(), stop_request))
        try:
            with interrupts.blocked():  # the workers start with the signals blocked (see _worker_init)
                futures = [pool.submit(_worker, (factory, out, c, threads, i, False)) for i, c in enumerate(chunks)]
            waiting, failed = set(futures), None
            while waiting:  # until every worker has ended: a stopped one ends at its next safe point
                done, waiting = wait_futures(waiting, timeout=0.25, return_when=FIRST_EXCEPTION)
                failed = failed or next((f.exception() for f in done if f.exception() is not None
                                         and not isinstance(f.exception(), interrupts.Interrupted)), None)
                signum = interrupts.requested() or (signal.SIGTERM if failed is not None else 0)
                if signum and not stop_request.value:
                    stop_request.value = signum  # the others stop too: the run fails or stops anyway
            if failed is not None:
                raise failed
            stopped = [f.exception() for f in futures if isinstance(f.exception(), interrupts.Interrupted)]
            signum = interrupts.requested() or (stopped[0].signum if stopped else None)
            if signum:
                raise interrupts.Interrupted(signum)
            return [f.result() for f in futures]
        except BrokenProcessPool as exc:
            interrupts.await_hard_stop()  # the workers died because a second signal killed them
            left = pending_shards(factory(), out, todo)
            raise WorkerDiedError(f"a --workers process died while rendering ({exc}); shards not written: {left}; "
                                  f"complete shards are kept: rerun the same command to finish") from None
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


class WorkerDiedError(RuntimeError):
    """A ``--workers`` process ended without finishing its shards (killed or crashed)."""


@dataclass
class SlurmOptions:
    """Resources of a SLURM array job; ``cpus_per_task`` is also Cycles' thread count. ``detach``: on SIGINT or
    SIGTERM leave the array running (and say how to cancel it) instead of cancelling it."""

    tasks: int = 4
    partition: str | None = None
    cpus_per_task: int | None = None
    timeout_min: int = 240
    mem_gb: float | None = None
    detach: bool = False


def _slurm_task(factory: JobFactory, out: Path, shards: list[int], threads: int | None, task: str | None = None) -> dict:
    # The progress file is named per array, from the task's own SLURM ids (see slurm.task_file_name).
    array, index = os.environ.get("SLURM_ARRAY_JOB_ID"), os.environ.get("SLURM_ARRAY_TASK_ID")
    name = slurm.task_file_name(f"{array}_{index}") if array and index else task
    render_shards(factory, out, shards, threads=threads, progress=False, task=name)
    # What submitit pickles as the result: nothing, since the submitter never reads it (the stats are in the
    # progress file).
    return {}


class SlurmRunError(RuntimeError):
    """Some array tasks of a SLURM run ended without finishing their shards; the message says which and how
    to finish them."""


def _submit(executor, factory: JobFactory, out: Path, chunks: list[list[int]], threads: int | None) -> list:
    """Submit the array job; :class:`OutputError` naming ``--slurm`` if the cluster does not take it."""
    from submitit.core.utils import FailedJobError

    tasks = len(chunks)
    try:
        return executor.map_array(_slurm_task, [factory] * tasks, [out] * tasks, chunks, [threads] * tasks,
                                  [f"task-{i}" for i in range(tasks)])
    except (FailedJobError, OSError) as exc:
        text = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
        raise OutputError(f"--slurm: sbatch could not submit the array job: {text[-1] if text else exc} (is the "
                          f"SLURM controller up? try: sinfo)") from None


def run_on_slurm(factory: JobFactory, out: Path, shards: Sequence[int] | None = None,
                 options: SlurmOptions | None = None, name: str = "xsection", progress: bool = True,
                 command: str | None = None) -> dict:
    """Render the shards as a SLURM array job (one Blender session per task), wait, then write the manifest.

    Task ``i`` renders pending shards ``i, i + tasks, ...``; each shard is atomic, so a failed or preempted
    task is finished by running the same command again (complete shards are skipped). Job logs go to
    ``out/slurm/``. The wait shows the total progress of all tasks (their progress files), the queue's pending,
    running and lost tasks, and reports a lost task the moment it is known while the others carry on
    (:func:`.slurm.wait_for_slurm_tasks`); if any task ended without finishing, :class:`SlurmRunError` names
    the tasks, the missing shards and ``command`` (default: this process's command line), which finishes them.
    A signal cancels the array (``scancel``), or with ``options.detach`` leaves it running and the lock with it,
    and raises :class:`~.interrupts.Interrupted` saying which.
    """
    import submitit

    options = options or SlurmOptions()
    check_run_options(1, options)
    out = Path(out)
    job = factory()
    shard_list = _shard_list(job, shards)
    missing = slurm.missing_tools()
    if missing:
        raise OutputError(f"--slurm: {', '.join(missing)} not on PATH: this machine has no SLURM client; run on "
                          f"the cluster's login node, or drop --slurm to render here")
    command = command or shlex.join(["xsection", *sys.argv[1:]])
    prepare_out(out)
    what = ("stopping; the array job is left running (--slurm-detach)" if options.detach else
            "stopping; the array job is cancelled")
    with interrupts.deferred(message=what):
        lock = _lock(out, command)
        try:
            with interrupts.on_hard_stop(lock.release):
                return _slurm_locked(submitit, factory, job, out, shard_list, options, name, progress, command, lock)
        finally:
            lock.release()


def _slurm_locked(submitit, factory: JobFactory, job: ShardJob, out: Path, shard_list: list[int],
                  options: SlurmOptions, name: str, progress: bool, command: str, lock: runlock.OutputLock) -> dict:
    check_existing_manifest(job, out)
    todo = pending_shards(job, out, shard_list)
    t0 = time.perf_counter()
    stats: dict = defaultdict(float)
    if not todo:
        return _report(job, out, stats, time.perf_counter() - t0)
    tasks = min(options.tasks, len(todo))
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
    if interrupts.requested():  # before anything is queued
        raise interrupts.Interrupted(interrupts.requested(),
                                     _interrupted_note(job, out, todo, extra="nothing was submitted; "))
    jobs = _submit(executor, factory, out, chunks, threads)
    array_id = jobs[0].job_id.split("_")[0]
    lock.set_array(array_id)
    print(f"submitted SLURM array job {array_id} ({tasks} tasks, {len(todo)} shards); "
          f"logs in {out / 'slurm'}", file=sys.stderr)
    task_ids = [j.job_id for j in jobs]
    logs = {j.job_id: j.paths.stderr for j in jobs}
    try:
        with progress_files.Monitor(out, _count_items(job, todo), bar=progress, desc=f"SLURM {array_id}",
                                    prefix=slurm.task_file_name(f"{array_id}_")) as monitor:
            outcomes = slurm.wait_for_slurm_tasks(
                out, array_id, task_ids, logs, on_status=monitor.set_status,
                on_lost=lambda task_id, why: slurm.print_line(slurm.lost_message(task_id, why)))
    except interrupts.Interrupted as exc:
        raise interrupts.Interrupted(exc.signum, _stop_array(job, out, todo, array_id, options.detach, lock)) from None
    failures = {}
    for task_id, (outcome, value) in outcomes.items():
        if outcome == "success":
            _add(stats, value)
        else:
            failures[task_id] = value
    left = pending_shards(job, out, todo)
    if failures or left:
        write_manifest(job, out)
        raise SlurmRunError(slurm.failure_message(array_id, failures, left, command))
    return _report(job, out, stats, time.perf_counter() - t0)


def _stop_array(job: ShardJob, out: Path, todo: list[int], array_id: str, detach: bool,
                lock: runlock.OutputLock) -> str:
    """Cancel (or with ``detach`` leave) the interrupted run's array job; returns what was done, for the message."""
    if detach:
        lock.keep = True  # the array still renders here: the lock stays until it leaves the queue
        return (f"SLURM array job {array_id} is left running (--slurm-detach); cancel it with: scancel {array_id}; "
                f"rerun the same command once it has ended to write the manifest")
    slurm.print_line(f"cancelling SLURM array job {array_id} (scancel {array_id}) ...")
    why = slurm.cancel(array_id)
    if why:
        lock.keep = True
        return (f"SLURM array job {array_id} could NOT be cancelled ({why}); cancel it with: scancel {array_id}; ")
    gone = slurm.wait_until_gone(array_id, timeout_s=60.0)
    sweep_stale_temporaries(out)
    if not gone:
        lock.keep = True
    return _interrupted_note(job, out, todo, extra=f"cancelled SLURM array job {array_id} (scancel {array_id})"
                             f"{'' if gone else ', some tasks are still ending'}; ")


def add_run_arguments(p) -> None:
    """The engine's command-line options, shared by every dataset command."""
    p.add_argument("--out", required=True, help="dataset folder (created; complete shards are kept on rerun; "
                                                "one run at a time: OUT/xsection.lock names the run that holds it)")
    p.add_argument("--shards", type=int, nargs="+", help="render only these shard indices")
    p.add_argument("--workers", type=int, default=1, help="parallel Blender processes (default 1)")
    p.add_argument("--preview", action="store_true", help="write previews/contact_sheet.png and stats afterwards")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    cluster = p.add_argument_group("cluster (SLURM, through submitit)")
    cluster.add_argument("--slurm", action="store_true", help="render as a SLURM array job and wait for it")
    cluster.add_argument("--slurm-tasks", type=int, default=4, help="array tasks (default 4)")
    cluster.add_argument("--slurm-partition", help="partition (default: the cluster's default)")
    cluster.add_argument("--slurm-cpus", type=int, help="CPUs per task (also Cycles' thread count)")
    cluster.add_argument("--slurm-timeout-min", type=int, default=240, help="time limit per task in minutes")
    cluster.add_argument("--slurm-mem-gb", type=float, help="memory per task")
    cluster.add_argument("--slurm-detach", action="store_true",
                         help="on Ctrl-C or SIGTERM, leave the array job running (its id and the scancel line are "
                              "printed) instead of cancelling it")


def run_from_args(factory: JobFactory, args, name: str = "xsection", renderer=None) -> dict:
    """Run a job as the engine's command-line options ask (local, ``--workers`` or ``--slurm``)."""
    errors = (SlurmRunError, WorkerDiedError, OutputError, runlock.LockedError, spec.SpecError)
    if args.slurm:
        options = SlurmOptions(args.slurm_tasks, args.slurm_partition, args.slurm_cpus, args.slurm_timeout_min,
                               args.slurm_mem_gb, getattr(args, "slurm_detach", False))
        try:
            return run_on_slurm(factory, Path(args.out), args.shards, options, name=name, progress=not args.quiet)
        except errors as exc:
            raise SystemExit(f"error: {exc}") from None
    try:
        return run(factory, Path(args.out), args.shards, args.workers, progress=not args.quiet, renderer=renderer)
    except errors as exc:
        raise SystemExit(f"error: {exc}") from None


def print_preview(out: Path) -> None:
    """Write the dataset's contact sheet and statistics and print their paths."""
    from xsection_toolkit.pipelines.dataset_preview import write_preview

    for path in write_preview(Path(out)):
        print(f"wrote {path}")
