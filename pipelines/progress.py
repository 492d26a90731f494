"""The run's progress as files: one small JSON file per rendering process, one aggregate, one bar.

Every process that renders shards (the one local process, each ``--workers`` process, each SLURM array task)
keeps ``OUT/progress/<task>.json`` up to date (:class:`TaskProgress`, rewritten atomically at most twice a
second). The process that started the run (the CLI's parent, the SLURM submitter) follows them with a
:class:`Monitor`: it sums them into totals with ETA, draws the one total bar (tqdm) and writes the sums to
``OUT/progress/total.json``, which is what the Blender panel shows. Files, not pipes, so nothing ever blocks
on a reader that is not reading, and the same files serve a local run, a process pool and a cluster.

A task file::

    {"task": "worker-1", "pid": 4242, "host": "node3", "state": "running" | "done" | "failed",
     "shards": [1, 3], "shards_done": [1], "total": 40, "done": 23, "samples": 23,
     "rate": 1.9,              # items/s since the task's first item started (Blender's start-up excluded)
     "started": 1765790000.1, "updated": 1765790012.4, "last_error": null | "RuntimeError: ...",
     "stats": {...}}           # with state "done": the task's stage timings and counts (name -> number)

SLURM tasks name their files per array (``task-<array>_<task>.json``), so the tasks of two arrays never share a
file, and the submitter's :class:`Monitor` reads only its own array's (``prefix``). Writes are best effort: a
progress file that cannot be written (a full disk) never stops a render; the shard write reports that.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import threading
import time
from pathlib import Path

from xsection_toolkit.dataset_spec.files import write_text_atomic

PROGRESS_DIR = "progress"
TOTAL_FILE = "total.json"


def progress_dir(out: Path) -> Path:
    """``out/progress``: the task files and the aggregate."""
    return Path(out) / PROGRESS_DIR


def _write_json_atomic(path: Path, obj: dict) -> bool:
    """Write a progress file; False where it could not be written (a full disk, a folder removed meanwhile)."""
    # Rewritten every few seconds by several threads: a lost update is rewritten, so no fsync.
    try:
        write_text_atomic(path, json.dumps(obj, sort_keys=True), per_thread=True, fsync=False)
    except OSError:
        return False
    return True


class TaskProgress:
    """The progress file of one rendering process; ``total`` counts the items of its pending shards."""

    def __init__(self, out: Path, task: str, total: int, shards: list[int], min_interval_s: float = 0.5):
        self.path = progress_dir(out) / f"{task}.json"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.min_interval_s = min_interval_s
        self.state = {"task": task, "pid": os.getpid(), "host": socket.gethostname(), "state": "running",
                      "shards": list(shards), "shards_done": [], "total": int(total), "done": 0, "samples": 0,
                      "rate": 0.0, "started": time.time(), "updated": 0.0, "last_error": None}
        self._t_first: float | None = None  # when the first item started (after Blender's start-up)
        self._last_write = 0.0
        self.write()

    def begin_items(self) -> None:
        """Mark where rendering starts, so the rate is the render rate and not diluted by start-up."""
        if self._t_first is None:
            self._t_first = time.time()

    def advance(self, items: int = 1, samples: int = 0) -> None:
        """Count ``items`` rendered items giving ``samples`` samples (written at most every ``min_interval_s``)."""
        self.begin_items()
        self.state["done"] += items
        self.state["samples"] += samples
        self.write(force=False)

    def shard_done(self, shard: int) -> None:
        """Record a shard written under its final name."""
        self.state["shards_done"].append(int(shard))
        self.write()

    def fail(self, error: BaseException | str) -> None:
        """Mark the task failed with the last line of ``error`` as its ``last_error``."""
        text = error if isinstance(error, str) else f"{type(error).__name__}: {error}"
        self.state["state"], self.state["last_error"] = "failed", text.strip().splitlines()[-1] if text.strip() else text
        self.write()

    def finish(self, stats: dict | None = None) -> None:
        """Mark the task done, with its stage timings and counts (``name -> number``) if given."""
        self.state["state"] = "done"
        if stats is not None:
            self.state["stats"] = {str(k): float(v) for k, v in stats.items()}
        self.write()

    def write(self, force: bool = True) -> None:
        """Rewrite the file atomically (unless ``force`` is False and the last write is recent)."""
        now = time.time()
        if not force and now - self._last_write < self.min_interval_s:
            return
        if self._t_first is not None and now > self._t_first:
            self.state["rate"] = self.state["done"] / (now - self._t_first)
        self.state["updated"] = now
        _write_json_atomic(self.path, self.state)
        self._last_write = now


def clear(out: Path) -> None:
    """Remove the task files of an earlier run (called by the process that starts a run, before any task)."""
    d = progress_dir(out)
    if d.is_dir():
        for p in d.glob("*.json"):
            p.unlink(missing_ok=True)


def read_tasks(out: Path, prefix: str = "") -> list[dict]:
    """The task files under ``out/progress`` whose names start with ``prefix`` (the aggregate excluded), sorted
    by task name.

    A file that cannot be read or parsed, or is not a task file, is skipped: the writers replace files
    atomically, so this only happens for foreign files.
    """
    tasks = []
    for p in sorted(progress_dir(out).glob(f"{prefix}*.json")):
        if p.name == TOTAL_FILE:
            continue
        try:
            task = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(task, dict) and isinstance(task.get("task"), str):
            tasks.append(task)
    return tasks


def aggregate(tasks: list[dict], total: int | None = None, now: float | None = None) -> dict:
    """Totals over task files: ``done``/``total`` items, ``samples``, ``rate`` (items/s, summed over running
    tasks), ``eta_s`` (None while no rate is known), task names by state and the newest ``last_error``.

    ``total``: the run's item count when the caller knows it (tasks that have not started yet have no file).
    """
    now = time.time() if now is None else now
    done = sum(int(t.get("done", 0)) for t in tasks)
    total = sum(int(t.get("total", 0)) for t in tasks) if total is None else int(total)
    running = [t for t in tasks if t.get("state") == "running"]
    rate = sum(float(t.get("rate", 0.0)) for t in running)
    errors = sorted((t for t in tasks if t.get("last_error")), key=lambda t: t.get("updated", 0.0))
    remaining = max(total - done, 0)
    return {"done": done, "total": total, "samples": sum(int(t.get("samples", 0)) for t in tasks),
            "rate": rate, "eta_s": (remaining / rate) if rate > 0 else (0.0 if remaining == 0 and tasks else None),
            "running": [t["task"] for t in running], "finished": [t["task"] for t in tasks if t.get("state") == "done"],
            "failed": [t["task"] for t in tasks if t.get("state") == "failed"],
            "last_error": f"{errors[-1]['task']}: {errors[-1]['last_error']}" if errors else None,
            "tasks": len(tasks), "updated": now}


def read_progress(out: Path, total: int | None = None, prefix: str = "") -> dict:
    """:func:`aggregate` of the task files under ``out`` (those whose names start with ``prefix``)."""
    return aggregate(read_tasks(out, prefix), total)


class Monitor:
    """Follows the task files of a run: one total bar (tqdm, unless ``bar`` is False) and ``total.json``.

    Call :meth:`update` from a wait loop, or use it as a context manager to poll from a background thread
    while the calling thread renders or waits. ``prefix``: follow only the task files whose names start with it
    (one SLURM array's). :meth:`set_status` shows a status (a queue's pending and running tasks) after the bar.
    While a poller runs, the bar is redrawn every ``tick_s`` even without progress, so its clock moves while a
    queue is pending or a long render runs (default: every second on a terminal, every minute into a log file).
    """

    def __init__(self, out: Path, total: int, bar: bool = True, desc: str = "rendering", interval_s: float = 0.5,
                 prefix: str = "", tick_s: float | None = None):
        from tqdm import tqdm

        self.out, self.total, self.interval_s, self.prefix = Path(out), int(total), interval_s, prefix
        progress_dir(out).mkdir(parents=True, exist_ok=True)
        self.bar = tqdm(total=self.total, unit="item", desc=desc, disable=not bar, dynamic_ncols=True, file=sys.stderr)
        if tick_s is None:
            tick_s = 1.0 if getattr(sys.stderr, "isatty", lambda: False)() else 60.0
        self.tick_s = tick_s
        self.last: dict = {}
        self.status = ""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._drawn = time.monotonic()

    def _postfix(self) -> str:
        error = f"last error: {self.last['last_error'][:60]}" if self.last.get("last_error") else ""
        return "; ".join(p for p in (self.status, error) if p)

    def set_status(self, text: str) -> None:
        """Show ``text`` after the bar (redrawn now)."""
        with self._lock:
            self.status = text
            self.bar.set_postfix_str(self._postfix(), refresh=True)
            self._drawn = time.monotonic()

    def update(self) -> dict:
        """Read the task files, advance the bar, write ``total.json``; returns the aggregate."""
        with self._lock:
            self.last = read_progress(self.out, self.total, self.prefix)
            self.last["status"] = self.status
            if self.last["last_error"]:
                self.bar.set_postfix_str(self._postfix(), refresh=False)
            if self.last["done"] > self.bar.n:  # no redraw without progress: a log file gets one line per change
                self.bar.update(self.last["done"] - self.bar.n)
                self._drawn = time.monotonic()
            _write_json_atomic(progress_dir(self.out) / TOTAL_FILE, self.last)
            return self.last

    def tick(self) -> None:
        """Redraw the bar if it has not been drawn for ``tick_s``, so its clock shows the time passing."""
        with self._lock:
            if time.monotonic() - self._drawn >= self.tick_s:
                self.bar.refresh()
                self._drawn = time.monotonic()

    def _poll(self) -> None:
        while not self._stop.wait(self.interval_s):
            self.update()
            self.tick()

    def __enter__(self) -> "Monitor":
        self.update()
        self._thread = threading.Thread(target=self._poll, name="xsection-progress", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> dict:
        """Stop polling, take a last reading and close the bar; returns the final aggregate."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        last = self.update()
        self.bar.close()
        return last
