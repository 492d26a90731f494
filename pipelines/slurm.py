"""The SLURM side of the shard engine: queue queries, cancelling, and the wait for an array job's tasks.

Every cluster query has a time limit (a controller that is down must not hang the run). The wait learns how
each task ended from the JSON progress file the task writes (:mod:`.progress`: ``done`` with its stats, or
``failed`` with its error) and from the queue and accounting (``squeue``, ``sacct``); it never reads submitit's
result pickles, which anyone who can write ``OUT/slurm`` could turn into code run by the submitter.
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

from xsection_toolkit.pipelines import interrupts
from xsection_toolkit.pipelines import progress as progress_files

#: The client commands a ``--slurm`` run calls on the submitting machine.
TOOLS = ("sbatch", "squeue", "scancel")
#: squeue's compact states of a task that has not started yet.
PENDING_STATES = {"PD", "CF", "RQ", "RH", "RF", "RS", "S"}
#: sacct states of a task that has ended (for good).
ENDED_STATES = ("BOOT_FAIL", "CANCELLED", "COMPLETED", "DEADLINE", "FAILED", "NODE_FAIL", "OUT_OF_MEMORY",
                "PREEMPTED", "TIMEOUT")


def missing_tools() -> list[str]:
    """The SLURM client commands (:data:`TOOLS`) that are not on PATH."""
    return [t for t in TOOLS if shutil.which(t) is None]


def bounded(cmd: list[str], timeout_s: float) -> subprocess.CompletedProcess | None:
    """Run a cluster query with a time limit; None if it did not answer (not installed, hung, killed)."""
    try:
        return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, check=False)
    except (subprocess.TimeoutExpired, OSError):
        return None


def queue_states(array_id: str, timeout_s: float = 15.0) -> dict[str, str] | None:
    """``<array>_<task>`` -> squeue's compact state (``PD``, ``R``, ``CG``, ...) of the tasks still in the queue;
    None if squeue did not answer. A job the controller has already forgotten ("Invalid job id") has none."""
    r = bounded(["squeue", "--noheader", "--array", "--jobs", str(array_id), "--format", "%i|%t"], timeout_s)
    if r is None:
        return None
    if r.returncode != 0:
        return {} if "invalid job id" in r.stderr.lower() else None
    states = {}
    for line in r.stdout.splitlines():
        task_id, _, state = line.strip().partition("|")
        if task_id:
            states[task_id] = state.strip()
    return states


def slurm_queued_tasks(array_id: str, timeout_s: float = 15.0) -> set[str] | None:
    """The ``<array>_<task>`` ids still in the queue (pending, running, completing); None if squeue did not
    answer."""
    states = queue_states(array_id, timeout_s)
    return None if states is None else set(states)


def slurm_task_states(array_id: str, timeout_s: float = 15.0) -> dict[str, str]:
    """``<array>_<task>`` -> state from the accounting database (``sacct``); empty where the cluster keeps no
    accounting or sacct does not answer."""
    r = bounded(["sacct", "--noheader", "--parsable2", "--allocations", "--jobs", str(array_id),
                 "--format", "JobID,State"], timeout_s)
    if r is None or r.returncode != 0:
        return {}
    states = {}
    for line in r.stdout.splitlines():
        task_id, _, state = line.partition("|")
        if "[" not in task_id and state:
            states[task_id.strip()] = state.strip()
    return states


def cancel(array_id: str, timeout_s: float = 30.0) -> str | None:
    """``scancel`` the array job; None when done, else why it could not be cancelled."""
    r = bounded(["scancel", str(array_id)], timeout_s)
    if r is None:
        return "scancel did not answer"
    if r.returncode != 0:
        return (r.stderr.strip() or r.stdout.strip() or f"scancel exited {r.returncode}").splitlines()[-1]
    return None


def wait_until_gone(array_id: str, timeout_s: float, poll_s: float = 1.0) -> bool:
    """Wait up to ``timeout_s`` for every task of the array to leave the queue; True if they did."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        queued = queue_states(array_id, min(15.0, timeout_s))
        if queued == {}:
            return True
        time.sleep(poll_s)
    return False


def task_file_name(job_id: str) -> str:
    """The progress-file name (without ``.json``) of array task ``<array>_<task>``: unique per array, so two
    arrays rendering into one folder never write the same file."""
    return f"task-{job_id}"


def log_tail(path: Path) -> str:
    """The last non-empty line of a task's log, "" if there is none."""
    try:
        lines = [ln for ln in Path(path).read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return lines[-1].strip() if lines else ""


def _read_task(out: Path, job_id: str) -> dict | None:
    """The task's progress file as a dict, None while it does not exist or is not a JSON object."""
    path = progress_files.progress_dir(out) / f"{task_file_name(job_id)}.json"
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _plain_stats(stats) -> dict:
    """A task's stats as ``name -> finite float`` (anything else in a file that anyone could write is dropped)."""
    if not isinstance(stats, dict):
        return {}
    return {str(k): float(v) for k, v in stats.items()
            if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)}


def wait_for_slurm_tasks(out: Path, array_id: str, task_ids: list[str], logs: dict[str, Path],
                         poll_s: float = 2.0, query_timeout_s: float = 15.0, grace_s: float = 10.0,
                         on_status: Callable[[str], None] | None = None,
                         on_lost: Callable[[str, str], None] | None = None) -> dict[str, tuple[str, object]]:
    """Wait until every array task has ended; returns ``task id -> (outcome, value)``.

    ``outcome`` is ``"success"`` (value: the task's stats from its progress file), ``"error"`` (value: what the
    task raised, from its progress file) or ``"ended"`` (value: how it ended, for a task that left the queue
    without either: killed, cancelled, out of memory or time). A task that ``sacct`` reports ended is decided at
    once; without accounting a task gone from ``squeue`` gets ``grace_s`` for its last progress write to show
    (a shared file system may show it late). ``on_status`` gets "pending P, running R, lost L" whenever those
    change; ``on_lost`` gets ``(task id, why)`` the moment a task is known to have failed, while the others go on.
    Returns early by raising :class:`~.interrupts.Interrupted` when a signal arrives.
    """
    waiting = list(task_ids)
    outcomes: dict[str, tuple[str, object]] = {}
    gone_since: dict[str, float] = {}
    last_status = None
    while waiting:
        interrupts.check()
        queued = queue_states(array_id, query_timeout_s)
        states: dict[str, str] | None = None
        for task_id in list(waiting):
            info = _read_task(out, task_id)
            state = info.get("state") if info else None
            error = str(info.get("last_error") or "") if info else ""
            stopped = state == "failed" and error.startswith("interrupted by SIG")
            if state == "done":
                outcomes[task_id] = ("success", _plain_stats(info.get("stats")))
            elif stopped:  # SLURM's SIGTERM (scancel, preemption, time limit): stopped at a safe point
                if queued is None or task_id in queued:
                    continue  # it ends in a moment; sacct then says how
                states = slurm_task_states(array_id, query_timeout_s) if states is None else states
                ended, sig = states.get(task_id, ""), error.split()[2].rstrip(":")
                how = (f"ended {ended} after {sig}" if ended.startswith(ENDED_STATES) else
                       f"was stopped by {sig} (cancelled, preempted or out of time)")
                outcomes[task_id] = ("ended", f"{how}; its complete shards are kept (log: {logs[task_id]})")
                if on_lost:
                    on_lost(task_id, outcomes[task_id][1])
            elif state == "failed":
                error = str(info.get("last_error") or "an error")
                outcomes[task_id] = ("error", f"raised {error} (log: {logs[task_id]})")
                if on_lost:
                    on_lost(task_id, outcomes[task_id][1])
            elif queued is None or task_id in queued:
                gone_since.pop(task_id, None)
                continue
            else:
                first_gone = gone_since.setdefault(task_id, time.monotonic())
                states = slurm_task_states(array_id, query_timeout_s) if states is None else states
                ended = states.get(task_id, "")
                if not ended.startswith(ENDED_STATES) and time.monotonic() - first_gone < grace_s:
                    continue  # the progress file may not show its last write yet
                how = (f"ended {ended} without a result" if ended else
                       "left the queue without a result (killed, cancelled or out of time or memory; this "
                       "cluster keeps no job accounting to say which)")
                last = log_tail(logs[task_id])
                outcomes[task_id] = ("ended", f"{how} (log: {logs[task_id]}{'; last line: ' + last if last else ''})")
                if on_lost:
                    on_lost(task_id, outcomes[task_id][1])
            waiting.remove(task_id)
        if on_status:
            in_queue = queued or {}
            pending = sum(1 for t in waiting if in_queue.get(t) in PENDING_STATES)
            running = sum(1 for t in waiting if t in in_queue and in_queue[t] not in PENDING_STATES)
            lost = sum(1 for o, _ in outcomes.values() if o != "success")
            status = f"pending {pending}, running {running}, lost {lost}" + ("" if queued is not None else
                                                                             ", squeue does not answer")
            if status != last_status:
                on_status(status)
                last_status = status
        if waiting:
            interrupts.wait(poll_s)
    return outcomes


def failure_message(array_id: str, failures: dict[str, str], missing, command: str) -> str:
    """The message of a failed SLURM run: the tasks and why, the shards missing, the command to finish."""
    lines = [f"SLURM array job {array_id}: {len(failures)} task(s) did not finish:"]
    lines += [f"  task {task_id}: {why}" for task_id, why in sorted(failures.items())]
    lines.append(f"shards missing: {', '.join(str(k) for k in missing) or 'none'} "
                 f"(complete shards are kept; the manifest lists them)")
    lines.append(f"finish them with the same command: {command}")
    return "\n".join(lines)


def lost_message(task_id: str, why: str) -> str:
    """The line printed the moment a task is known to have failed."""
    return (f"SLURM task {task_id} lost: {why}; the other tasks carry on, and the run ends with an error "
            f"naming the missing shards (rerun the same command to finish them)")


def print_line(text: str) -> None:
    """A line on stderr that does not break a progress bar drawn there."""
    from tqdm import tqdm

    tqdm.write(text, file=sys.stderr)
