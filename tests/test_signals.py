"""SIGINT and SIGTERM: a run stops with a message and 130 / 143, keeps only complete shards and leaves no process.

The first tests drive :mod:`xsection_toolkit.pipelines.interrupts` in this process (fast); the others send real
signals to a real ``xsection dataset`` while it renders (Blender), in one process and with ``--workers``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.dataset_spec.config import load_config
from xsection_toolkit.pipelines import engine, interrupts, progress, synthetic

# -- the handlers, in this process ---------------------------------------------------------------------------


def test_outside_a_render_a_signal_raises_at_once_with_its_exit_status():
    with pytest.raises(interrupts.Interrupted) as stopped:
        with interrupts.installed():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises here, long before the sleep ends
    assert stopped.value.signum == signal.SIGTERM and stopped.value.status == 143
    assert isinstance(stopped.value, KeyboardInterrupt)  # so `except Exception` does not swallow it
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # the previous handler is back
    assert interrupts.requested() is None


def test_inside_deferred_a_signal_waits_for_the_next_check():
    reached = []
    with pytest.raises(interrupts.Interrupted) as stopped:
        with interrupts.deferred():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.2)  # what Cycles' render callback would swallow: nothing is raised here
            reached.append("after the render")
            assert interrupts.requested() == signal.SIGINT
            interrupts.check()
            reached.append("never")
    assert reached == ["after the render"] and stopped.value.status == 130
    assert interrupts.requested() is None


def test_a_deferred_block_that_ends_after_a_signal_raises_on_leaving():
    with pytest.raises(interrupts.Interrupted, match="interrupted by SIGTERM: kept 3 shards"):
        with interrupts.deferred(note="kept 3 shards"):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.2)


def test_an_ignored_sigint_stays_ignored():
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        with interrupts.installed():
            assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN
            assert signal.getsignal(signal.SIGTERM) != signal.SIG_DFL
    finally:
        signal.signal(signal.SIGINT, previous)


@pytest.mark.slow  # processes or odometry: seconds each, in make test, not the fast tier
def test_monitor_clock_ticks_without_progress_and_shows_the_queue_status(tmp_path, capsys):
    """The SLURM wait's bar: its clock moves while nothing finishes, and it shows pending / running / lost."""
    with progress.Monitor(tmp_path, total=4, bar=True, desc="SLURM 7", interval_s=0.1, tick_s=0.2) as mon:
        mon.set_status("pending 2, running 0, lost 0")
        time.sleep(2.3)  # no task file: nothing progresses
    drawn = capsys.readouterr().err.replace("\r", "\n").splitlines()
    clocks = {line.split("[")[1][:5] for line in drawn if "pending 2, running 0, lost 0" in line}
    assert {"00:01", "00:02"} <= clocks, drawn  # redrawn while nothing finished: the time shown moves


# -- real runs -----------------------------------------------------------------------------------------------

#: Many items of one sample each at a few samples per pixel: the run is still rendering when it is signalled.
LONG = {
    "objects": {"type": "embedded", "names": ["tomato_soup_can"]},
    "views_per_object": 24,
    "samples_per_shard": 1,
    "image": {"width": 320, "height": 240, "intrinsics": "nyu"},
    "background": {"type": "procedural", "count": 2},
    "render": {"samples": 16, "denoise": False},
    "camera": {"distance_m": [0.3, 0.5]},
    "validation_fraction": 0.0,
}


def _start(tmp_path: Path, *args: str, config: dict = LONG) -> tuple[subprocess.Popen, Path, Path]:
    cfg = tmp_path / "config.yaml"
    cfg.write_text(yaml.safe_dump(config))
    out = tmp_path / "out"
    log = tmp_path / "stderr.log"
    # A session of its own, as a terminal's foreground job is a group: killpg() is the terminal's Ctrl-C.
    proc = subprocess.Popen([sys.executable, "-m", "xsection_toolkit.cli", "dataset", "--config", str(cfg),
                             "--out", str(out), "--quiet", *args],
                            stdout=subprocess.DEVNULL, stderr=open(log, "w"), start_new_session=True)
    return proc, out, log


def _rendered(out: Path) -> int:
    return sum(int(t.get("done", 0)) for t in progress.read_tasks(out))


def _wait_rendering(proc: subprocess.Popen, out: Path, log: Path, items: int = 1, timeout_s: float = 240) -> None:
    deadline = time.time() + timeout_s
    while _rendered(out) < items:
        assert proc.poll() is None, log.read_text()
        assert time.time() < deadline, "the run never rendered"
        time.sleep(0.1)


def _children(pid: int) -> list[int]:
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            found.append(int(stat.parent.name))
    return found


def _workers(pid: int) -> list[int]:
    """The ``--workers`` processes of ``pid`` (its spawned children; not multiprocessing's resource tracker)."""
    found = []
    for child in _children(pid):
        try:
            if "spawn_main" in Path(f"/proc/{child}/cmdline").read_text():
                found.append(child)
        except OSError:
            pass
    return found


def _outlived(pids: list[int], grace_s: float = 5.0) -> list[int]:
    deadline = time.time() + grace_s
    while any(_alive(p) for p in pids) and time.time() < deadline:
        time.sleep(0.1)
    return [p for p in pids if _alive(p)]


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _check_left_behind(out: Path, config: dict) -> list[int]:
    """Every shard file left is complete (checksums verify); no temporary, no lock; returns the shard indices."""
    job = synthetic.job(config)()
    shards = sorted(int(p.stem.split("-")[1]) for p in (out / spec.SHARD_DIR).glob("shard-*.h5"))
    for k in shards:
        assert engine.stale_reason(job, out, k) is None, f"shard {k}: {engine.stale_reason(job, out, k)}"
    assert not [p for p in out.rglob("*") if ".tmp-" in p.name], "temporary files left"
    assert not (out / "xsection.lock").exists(), "the lock outlived the run"
    manifest = json.loads((out / spec.MANIFEST).read_text())
    assert [e["file"] for e in manifest["shards"]] == [spec.shard_name(k) for k in shards]
    assert manifest["complete"] is False
    return shards


@pytest.mark.blender
@pytest.mark.parametrize("sig, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_stops_a_local_run_after_the_current_render(tmp_path, sig, status):
    proc, out, log = _start(tmp_path)
    try:
        _wait_rendering(proc, out, log)
        os.kill(proc.pid, sig)
        rc = proc.wait(timeout=120)  # one render of a few samples, not the 23 items left
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    err = log.read_text()
    assert rc == status, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert f"xsection dataset: interrupted by {sig.name}: " in err and "rerun the same command to finish" in err, err
    shards = _check_left_behind(out, load_config(tmp_path / "config.yaml"))
    assert 1 <= len(shards) < LONG["views_per_object"], shards


@pytest.mark.blender
def test_ctrl_c_of_a_workers_run_stops_every_process(tmp_path):
    """The terminal's Ctrl-C reaches the whole process group: parent and workers stop, none is left."""
    proc, out, log = _start(tmp_path, "--workers", "2")
    try:
        _wait_rendering(proc, out, log, items=2)
        workers = _workers(proc.pid)
        assert len(workers) == 2, workers
        os.killpg(proc.pid, signal.SIGINT)
        rc = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    err = log.read_text()
    assert rc == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert not _outlived(workers), "worker processes outlived the run"
    shards = _check_left_behind(out, load_config(tmp_path / "config.yaml"))
    assert 2 <= len(shards) < LONG["views_per_object"], shards


@pytest.mark.blender
def test_sigterm_to_the_parent_alone_stops_its_workers_and_a_second_one_stops_at_once(tmp_path):
    # Renders of seconds each, so the second signal lands while the first waits for the current render (with
    # LONG's, the workers sometimes finished theirs within the 0.3 s between the two signals).
    proc, out, log = _start(tmp_path, "--workers", "2", config={**LONG, "render": {"samples": 512, "denoise": False}})
    try:
        _wait_rendering(proc, out, log, items=1)
        workers = _workers(proc.pid)
        assert len(workers) == 2, workers
        os.kill(proc.pid, signal.SIGTERM)
        time.sleep(0.3)
        os.kill(proc.pid, signal.SIGTERM)
        t = time.time()
        rc = proc.wait(timeout=60)
        took = time.time() - t
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    err = log.read_text()
    assert rc == 143, err
    assert "SIGTERM again: stopped at once" in err and "Traceback" not in err, err
    assert took < 10, took
    assert not _outlived(workers), "worker processes outlived the run"
    assert not [p for p in out.rglob("*") if ".tmp-" in p.name], "temporary files left"
    assert not (out / "xsection.lock").exists()
    job = synthetic.job(load_config(tmp_path / "config.yaml"))()
    for p in (out / spec.SHARD_DIR).glob("shard-*.h5"):
        assert engine.stale_reason(job, out, int(p.stem.split("-")[1])) is None, p
    # The rerun finishes what was left.
    r = subprocess.run([sys.executable, "-m", "xsection_toolkit.cli", "dataset", "--config",
                        str(tmp_path / "config.yaml"), "--out", str(out), "--quiet", "--shards", "0", "1", "2"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr


@pytest.mark.blender
def test_ctrl_c_stops_a_render_outside_the_shard_engine(tmp_path):
    """``xsection tabletop`` renders through Blender without the engine's safe points: the signal, dropped by
    Cycles' callback where it first lands, is raised again once the render is back in toolkit code."""
    out = tmp_path / "seq"
    log = tmp_path / "stderr.log"
    proc = subprocess.Popen([sys.executable, "-m", "xsection_toolkit.cli", "tabletop", "--out", str(out), "--frames",
                             "30", "--samples", "8", "--width", "320", "--height", "240"],
                            stdout=subprocess.DEVNULL, stderr=open(log, "w"), start_new_session=True)
    try:
        deadline = time.time() + 240
        while not [f for f in (out / "frames").glob("*.npz") if ".tmp-" not in f.name]:  # a whole frame
            assert proc.poll() is None, log.read_text()
            assert time.time() < deadline, "no frame was rendered"
            time.sleep(0.1)
        os.killpg(proc.pid, signal.SIGINT)
        rc = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    err = log.read_text()
    assert rc == 130, err
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err
    assert err.rstrip().endswith("xsection tabletop: interrupted by SIGINT"), err
    frames = list((out / "frames").glob("*"))
    assert 1 <= len(frames) < 30 and not [f for f in frames if ".tmp-" in f.name], frames
