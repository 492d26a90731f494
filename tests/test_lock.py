"""Who may write an output folder: one run at a time (``OUT/xsection.lock``), and the SLURM wait, which reads
what the tasks wrote as JSON and never unpickles a file from ``OUT/slurm``. Fast: no Blender, no cluster."""

from __future__ import annotations

import json
import os
import pickle
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from xsection_toolkit.pipelines import engine, progress, runlock, slurm


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _plant(out: Path, **holder) -> Path:
    base = {"pid": os.getpid(), "pid_start": runlock._pid_start(os.getpid()), "host": socket.gethostname(),
            "slurm_array": None, "started": 1.0, "started_utc": "2026-12-23 10:00:00 UTC", "command": "xsection x"}
    path = out / runlock.LOCK_FILE
    path.write_text(json.dumps({**base, **holder}))
    return path


def test_a_second_lock_on_a_folder_is_refused_naming_the_holder(tmp_path):
    first = runlock.OutputLock(tmp_path, command="xsection dataset --out a")
    first.acquire()
    holder = json.loads((tmp_path / runlock.LOCK_FILE).read_text())
    assert holder["pid"] == os.getpid() and holder["host"] == socket.gethostname() and holder["started"] > 0
    with pytest.raises(runlock.LockedError) as refused:
        runlock.OutputLock(tmp_path).acquire()
    text = str(refused.value)
    assert f"--out {tmp_path} is in use by another run: pid {os.getpid()} on host {socket.gethostname()}" in text
    assert "(xsection dataset --out a)" in text and f"process {os.getpid()} still runs" in text
    first.release()
    assert not (tmp_path / runlock.LOCK_FILE).exists()
    assert not [p for p in tmp_path.iterdir()], "temporaries left"


def test_a_lock_is_taken_by_exactly_one_of_many_at_once(tmp_path):
    """Created with one atomic step (link / O_EXCL): of 8 threads racing, one wins and 7 are refused."""
    won, refused = [], []
    start = threading.Barrier(8)

    def take():
        lock = runlock.OutputLock(tmp_path)
        start.wait()
        try:
            lock.acquire()
            won.append(lock)
        except runlock.LockedError:
            refused.append(lock)

    threads = [threading.Thread(target=take) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(won) == 1 and len(refused) == 7


@pytest.mark.slow  # processes or odometry: seconds each, in make test, not the fast tier
def test_of_processes_racing_for_a_lock_one_wins(tmp_path):
    """The same across processes (what two runs are), released only by its holder."""
    go = tmp_path / "go"
    code = ("import sys, time, pathlib\n"
            "from xsection_toolkit.pipelines import runlock\n"
            f"while not pathlib.Path({str(go)!r}).exists(): time.sleep(0.001)\n"
            f"lock = runlock.OutputLock(pathlib.Path({str(tmp_path)!r}))\n"
            "try:\n    lock.acquire(); print('won'); time.sleep(1.0); lock.release()\n"
            "except runlock.LockedError: print('refused')\n")
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True) for _ in range(6)]
    time.sleep(0.5)  # all of them started and waiting
    go.touch()
    results = sorted(p.communicate(timeout=60)[0].strip() for p in procs)
    assert results == ["refused"] * 5 + ["won"], results
    assert not (tmp_path / runlock.LOCK_FILE).exists()


def test_the_lock_of_a_dead_process_is_taken_over_with_a_warning(tmp_path, capsys):
    dead = _dead_pid()
    _plant(tmp_path, pid=dead, pid_start=None)
    lock = runlock.OutputLock(tmp_path)
    lock.acquire()
    assert json.loads((tmp_path / runlock.LOCK_FILE).read_text())["pid"] == os.getpid()
    err = capsys.readouterr().err
    assert "warning:" in err and "taking over the lock of a run that is gone" in err and f"process {dead} no longer runs" in err
    lock.release()


def test_a_reused_pid_does_not_keep_a_stale_lock(tmp_path, capsys):
    """The holder's pid now belongs to another process (this one, started at another time): stale."""
    _plant(tmp_path, pid_start=(runlock._pid_start(os.getpid()) or 0) + 12345)
    runlock.OutputLock(tmp_path).acquire()
    assert "taking over" in capsys.readouterr().err


def test_a_holder_on_another_host_is_refused_with_the_file_to_delete(tmp_path):
    _plant(tmp_path, host="node-elsewhere-17", pid=4242)
    with pytest.raises(runlock.LockedError, match=r"cannot be checked from .*; if that run is over, delete .*xsection\.lock"):
        runlock.OutputLock(tmp_path).acquire()


def test_a_slurm_array_holds_the_folder_while_queued_and_is_stale_once_gone(tmp_path, capsys):
    _plant(tmp_path, pid=_dead_pid(), pid_start=None, slurm_array="77")
    with pytest.raises(runlock.LockedError) as refused:
        runlock.OutputLock(tmp_path).acquire(queue=lambda array: {"77_0": "R", "77_1": "PD"})
    assert "SLURM array 77 still has 2 task(s) in the queue" in str(refused.value)
    assert "scancel 77" in str(refused.value)
    with pytest.raises(runlock.LockedError, match="squeue does not answer"):
        runlock.OutputLock(tmp_path).acquire(queue=lambda array: None)
    runlock.OutputLock(tmp_path).acquire(queue=lambda array: {})
    assert "SLURM array 77 has left the queue" in capsys.readouterr().err


def test_a_foreign_file_in_the_lock_place_is_refused(tmp_path):
    (tmp_path / runlock.LOCK_FILE).write_text("not json")
    with pytest.raises(runlock.LockedError, match="not a lock this tool wrote"):
        runlock.OutputLock(tmp_path).acquire()


@pytest.mark.slow  # processes or odometry: seconds each, in make test, not the fast tier
def test_a_second_local_run_on_the_folder_is_refused_by_the_cli(tmp_path):
    """The command line's answer when another run holds --out: exit 1, the holder named, nothing touched."""
    out = tmp_path / "out"
    out.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        _plant(out, pid=holder.pid, pid_start=runlock._pid_start(holder.pid), command="xsection dataset --out out")
        cfg = tmp_path / "c.json"
        cfg.write_text(json.dumps({"objects": {"type": "embedded", "names": ["tomato_soup_can"]},
                                   "views_per_object": 1, "background": {"type": "procedural", "count": 1}}))
        r = subprocess.run([sys.executable, "-m", "xsection_toolkit.cli", "dataset", "--config", str(cfg), "--out",
                            str(out), "--quiet"], capture_output=True, text=True, timeout=120)
    finally:
        holder.kill()
        holder.wait()
    assert r.returncode == 1, r.stderr
    assert f"error: --out {out} is in use by another run: pid {holder.pid}" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
    assert sorted(p.name for p in out.iterdir()) == [runlock.LOCK_FILE]


# -- the SLURM wait, with the queue answered by the test ---------------------------------------------------


class Payload:
    """A pickle that, when loaded, creates a file: proof that something unpickled it."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_the_slurm_wait_never_unpickles_the_result_files(tmp_path, monkeypatch):
    """Payloads planted where submitit writes its results run nothing: the outcome comes from the JSON task
    files (done with stats, failed with the error) and the queue."""
    out = tmp_path / "out"
    (out / "slurm").mkdir(parents=True)
    marker = tmp_path / "payload-ran"
    array = "55"
    for i in range(3):
        (out / "slurm" / f"{array}_{i}_0_result.pkl").write_bytes(pickle.dumps(Payload(marker)))
    a = progress.TaskProgress(out, slurm.task_file_name(f"{array}_0"), total=2, shards=[0])
    a.finish({"samples": 2.0, "render_rgb": 1.5})
    b = progress.TaskProgress(out, slurm.task_file_name(f"{array}_1"), total=2, shards=[1])
    b.fail(RuntimeError("Cycles ran out of memory"))
    monkeypatch.setattr(slurm, "queue_states", lambda array_id, timeout_s=15.0: {})
    monkeypatch.setattr(slurm, "slurm_task_states", lambda array_id, timeout_s=15.0: {f"{array}_2": "CANCELLED by 0"})
    lost = []
    outcomes = slurm.wait_for_slurm_tasks(out, array, [f"{array}_{i}" for i in range(3)],
                                          {f"{array}_{i}": out / "slurm" / f"{array}_{i}_0_log.err" for i in range(3)},
                                          poll_s=0.01, on_lost=lambda t, why: lost.append(t))
    assert not marker.exists(), "a result pickle was unpickled"
    assert outcomes[f"{array}_0"] == ("success", {"samples": 2.0, "render_rgb": 1.5})
    assert outcomes[f"{array}_1"][0] == "error" and "Cycles ran out of memory" in outcomes[f"{array}_1"][1]
    assert outcomes[f"{array}_2"][0] == "ended" and "ended CANCELLED by 0 without a result" in outcomes[f"{array}_2"][1]
    assert sorted(lost) == [f"{array}_1", f"{array}_2"]
    assert not hasattr(engine, "_read_result")


@pytest.mark.slow  # processes or odometry: seconds each, in make test, not the fast tier
def test_a_lost_task_is_reported_while_the_others_still_run(tmp_path, monkeypatch):
    """Without accounting a task gone from the queue without a result is lost after the grace period, said at
    once, and the wait goes on for the task still running; the status counts pending, running and lost."""
    out = tmp_path / "out"
    array = "56"
    queue = {f"{array}_0": "R", f"{array}_1": "PD"}
    monkeypatch.setattr(slurm, "queue_states", lambda array_id, timeout_s=15.0: dict(queue))
    monkeypatch.setattr(slurm, "slurm_task_states", lambda array_id, timeout_s=15.0: {})
    events: list[tuple[float, str]] = []
    t0 = time.monotonic()

    def script():
        time.sleep(0.3)
        queue[f"{array}_1"] = "R"
        time.sleep(0.3)
        del queue[f"{array}_0"]  # killed hard: no progress file says done
        time.sleep(1.5)
        progress.TaskProgress(out, slurm.task_file_name(f"{array}_1"), total=1, shards=[1]).finish({})
        del queue[f"{array}_1"]

    threading.Thread(target=script, daemon=True).start()
    outcomes = slurm.wait_for_slurm_tasks(
        out, array, [f"{array}_0", f"{array}_1"], {f"{array}_0": out / "log0", f"{array}_1": out / "log1"},
        poll_s=0.05, grace_s=0.5, on_status=lambda s: events.append((time.monotonic() - t0, s)),
        on_lost=lambda t, why: events.append((time.monotonic() - t0, f"lost {t}")))
    statuses = [s for _, s in events]
    assert statuses[0] == "pending 1, running 1, lost 0", statuses
    assert "pending 0, running 2, lost 0" in statuses and "pending 0, running 1, lost 1" in statuses, statuses
    lost_at = next(t for t, s in events if s == f"lost {array}_0")
    assert lost_at < 2.0, events  # gone at 0.6 s, lost at about 1.1 s: before task 1 ends (2.1 s)
    assert outcomes[f"{array}_0"][0] == "ended" and "keeps no job accounting" in outcomes[f"{array}_0"][1]
    assert outcomes[f"{array}_1"][0] == "success"
