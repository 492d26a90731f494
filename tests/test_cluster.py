"""Batch rendering on a real SLURM cluster, of both kinds: with job accounting (slurmdbd) and without.

scripts/slurm-up.sh starts either kind; the ``cluster`` fixture switches the running cluster to each in turn (once
per kind for the whole module) and leaves it without accounting, the kind .ci/run starts.
"""

from __future__ import annotations

import json
import os
import pickle
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml

from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.pipelines.slurm import slurm_task_states
from xsection_toolkit.pipelines.validate import validate_dataset

pytestmark = [pytest.mark.blender, pytest.mark.slurm]

SLURM_UP = Path(__file__).resolve().parents[1] / "scripts" / "slurm-up.sh"
# Cluster kind -> the AccountingStorageType slurmctld must report for it.
KINDS = {"accounting": "accounting_storage/slurmdbd", "no-accounting": "accounting_storage/none"}


def slurm_up() -> bool:
    if shutil.which("sinfo") is None:
        return False
    r = subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True)
    return r.returncode == 0 and any(s in r.stdout for s in ("idle", "mixed", "alloc"))


def accounting_storage() -> str | None:
    """The AccountingStorageType of the running slurmctld, or None if it does not answer."""
    r = subprocess.run(["scontrol", "show", "config"], capture_output=True, text=True, timeout=30)
    found = re.search(r"^AccountingStorageType\s*=\s*(\S+)", r.stdout, re.M)
    return found.group(1) if r.returncode == 0 and found else None


def switch_cluster(kind: str) -> None:
    r = subprocess.run(["bash", str(SLURM_UP), "--accounting" if kind == "accounting" else "--no-accounting"],
                       capture_output=True, text=True, timeout=600)
    if r.returncode != 0:
        pytest.fail(f"scripts/slurm-up.sh could not start the cluster {kind}:\n{r.stdout}{r.stderr}", pytrace=False)


@pytest.fixture(scope="module", params=list(KINDS))
def cluster(request):
    """The running cluster switched to the kind this parameter names; checked, so no kind is tested twice."""
    kind = request.param
    required = os.environ.get("XSECTION_REQUIRE_SLURM") == "1"
    if not required:
        # Locally the daemons are switched only on a machine where someone started a cluster.
        if not slurm_up():
            pytest.skip("no SLURM cluster answers (start one with scripts/slurm-up.sh; CI does)")
        if kind == "accounting" and shutil.which("slurmdbd") is None:
            pytest.skip("slurmdbd is not installed (scripts/slurm-up.sh --accounting installs and starts it)")
    switch_cluster(kind)
    try:
        assert accounting_storage() == KINDS[kind], accounting_storage()
        sacct = subprocess.run(["sacct", "--noheader", "-X", "--starttime", "now"], capture_output=True, text=True,
                               timeout=30)
        assert (sacct.returncode == 0) == (kind == "accounting"), sacct.stderr
        yield kind
    finally:
        if kind == "accounting":
            switch_cluster("no-accounting")


def test_slurm_array_job_renders_the_same_shards_as_a_local_run(cluster, tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump({"objects": {"type": "embedded", "names": ["sugar_box", "tuna_fish_can"]},
                                   "views_per_object": 3, "samples_per_shard": 2, "image": {"width": 320, "height": 240},
                                   "render": {"samples": 2, "denoise": False}, "background": {"type": "procedural", "count": 3}}))
    def run(*a):
        return subprocess.run([sys.executable, "-m", "xsection_toolkit.cli", "dataset", "--config", str(cfg), *a],
                              capture_output=True, text=True, timeout=600)
    r = run("--out", str(tmp_path / "cluster"), "--slurm", "--slurm-tasks", "2", "--slurm-cpus", "1", "--quiet")
    assert r.returncode == 0, r.stderr
    submitted = re.search(r"submitted SLURM array job (\d+)", r.stderr)
    assert submitted, r.stderr
    report = validate_dataset(tmp_path / "cluster")
    assert report.ok and report.samples == 6 and report.shards == 3, report.problems
    assert list((tmp_path / "cluster" / "slurm").glob("*_log.out")), "submitit logs missing"
    r = run("--out", str(tmp_path / "local"), "--shards", "2", "--quiet")
    assert r.returncode == 0, r.stderr
    with h5py.File(tmp_path / "cluster" / "shards" / "shard-00002.h5") as a, h5py.File(tmp_path / "local" / "shards" / "shard-00002.h5") as b:
        for f in ("depth", "mask", "thickness", "crop_box"):
            np.testing.assert_array_equal(a[f][()], b[f][()], err_msg=f)
    if cluster == "accounting":
        # The database recorded the array job's tasks (the kind is real, not a cluster that merely answers sacct).
        array_id = submitted.group(1)
        assert slurm_task_states(array_id) == {f"{array_id}_0": "COMPLETED", f"{array_id}_1": "COMPLETED"}


def test_a_task_killed_hard_ends_the_wait_with_a_message_and_a_rerun_finishes(cluster, tmp_path):
    # 3 shards of 4 samples at 128 spp: task 0 renders shards 0 and 2, task 1 shard 1. SLURM's kill sends SIGTERM
    # first (which submitit's tasks ignore) and SIGKILL KillWait later: scripts/slurm-up.sh sets it to 5 s (the
    # default 30 s let an idle machine finish task 0's 8 samples before the SIGKILL), far below task 0's work.
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump({"objects": {"type": "embedded", "names": ["sugar_box", "tuna_fish_can"]},
                                   "views_per_object": 6, "samples_per_shard": 4, "image": {"width": 640, "height": 480},
                                   "render": {"samples": 128, "denoise": False}, "background": {"type": "procedural", "count": 3}}))
    out = tmp_path / "cluster"
    cmd = [sys.executable, "-m", "xsection_toolkit.cli", "dataset", "--config", str(cfg), "--out", str(out),
           "--slurm", "--slurm-tasks", "2", "--slurm-cpus", "1"]
    log = open(tmp_path / "submit.log", "w+")
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, text=True)
    array_id = None
    try:
        deadline = time.time() + 300
        while array_id is None or not (out / "progress" / f"task-{array_id}_0.json").exists():
            assert proc.poll() is None, (tmp_path / "submit.log").read_text()
            assert time.time() < deadline, "task 0 never started"
            found = re.search(r"submitted SLURM array job (\d+)", (tmp_path / "submit.log").read_text())
            array_id = found.group(1) if found else None
            time.sleep(0.2)
        # The task files are named per array, so another array's tasks never write this one's.
        assert json.loads((out / "progress" / f"task-{array_id}_0.json").read_text())["host"]
        subprocess.run(["scancel", "--signal=KILL", f"{array_id}_0"], check=True, timeout=30)
        killed_at = time.time()
        # The loss is reported the moment it is known (sacct at once; without accounting after the grace
        # period), while task 1 still renders: not when every other task has ended.
        lost_line = f"SLURM task {array_id}_0 lost: "
        while lost_line not in (tmp_path / "submit.log").read_text():
            assert proc.poll() is None, "the run ended before it reported the lost task"
            assert time.time() - killed_at < 120, "the lost task was never reported"
            time.sleep(0.2)
        reported_after = time.time() - killed_at
        assert proc.poll() is None and reported_after < 60, reported_after
        # Bounded: task 1's shard, KillWait and the wait's grace period; never forever.
        rc = proc.wait(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            if array_id:
                subprocess.run(["scancel", array_id], timeout=30, check=False)
    text = (tmp_path / "submit.log").read_text()
    assert rc != 0, text
    assert time.time() - killed_at < 300
    # The step's kill reaches the task as SIGTERM first (KillWait before SIGKILL): it stops at its next safe point
    # and says so in its progress file, or, killed before that, it ends without a result.
    assert f"task {array_id}_0: " in text, text
    if cluster == "accounting":
        # The state comes from sacct (SLURM records a job signalled with SIGKILL as CANCELLED, by the uid that sent
        # it), unless the task's own progress file said first that SIGTERM stopped it.
        assert (re.search(rf"task {array_id}_0: ended (CANCELLED( by \d+)?|FAILED) (without a result|after SIGTERM)",
                          text) or f"task {array_id}_0: was stopped by SIGTERM (cancelled, preempted or out of time)"
                in text), text
        assert "keeps no job accounting" not in text, text
    else:
        assert (f"task {array_id}_0: was stopped by SIGTERM (cancelled, preempted or out of time)" in text or
                f"task {array_id}_0: left the queue without a result" in text and "keeps no job accounting" in text), text
    assert f"task {array_id}_1" not in text, "task 1 finished and must not be reported"
    missing = re.search(r"shards missing: ([\d, ]+)", text).group(1)
    missing = {int(k) for k in missing.split(",")}
    done = {int(p.stem.split("-")[1]) for p in (out / "shards").glob("shard-*.h5")}
    assert 2 in missing and missing <= {0, 2} and missing == set(range(3)) - done, (missing, done)
    assert "finish them with the same command: xsection dataset --config" in text
    assert "the other tasks carry on" in text
    assert "Traceback" not in text
    # The total bar was drawn while waiting.
    assert f"SLURM {array_id}" in text

    # The rerun (the same command) renders only the missing shards and completes the dataset.
    r = subprocess.run(cmd + ["--quiet"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert f"{len(missing)} shards)" in r.stderr
    report = validate_dataset(out)
    assert report.ok and report.samples == 12 and report.shards == 3, report.problems
    k = max(missing)
    local = subprocess.run([sys.executable, "-m", "xsection_toolkit.cli", "dataset", "--config", str(cfg), "--out",
                            str(tmp_path / "local"), "--shards", str(k), "--quiet"], capture_output=True, text=True,
                           timeout=600)
    assert local.returncode == 0, local.stderr
    with h5py.File(out / "shards" / spec.shard_name(k)) as a, h5py.File(tmp_path / "local" / "shards" / spec.shard_name(k)) as b:
        for f in ("depth", "mask", "thickness", "crop_box"):
            np.testing.assert_array_equal(a[f][()], b[f][()], err_msg=f)


# -- signals, the lock, the results, a controller that is down -------------------------------------------------

#: Two tasks of two shards each, slow enough at 64 spp on one CPU to be signalled mid-run.
SLOW = {"objects": {"type": "embedded", "names": ["tomato_soup_can"]}, "views_per_object": 4, "samples_per_shard": 1,
        "image": {"width": 320, "height": 240}, "render": {"samples": 64, "denoise": False},
        "background": {"type": "procedural", "count": 2}, "validation_fraction": 0.0}


class Payload:
    """A pickle that creates a file when loaded: proof that the submitter unpickled it."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def _submit(tmp_path: Path, *extra: str, samples: int = SLOW["render"]["samples"]):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump({**SLOW, "render": {"samples": samples, "denoise": False}}))
    out = tmp_path / "cluster"
    cmd = [sys.executable, "-m", "xsection_toolkit.cli", "dataset", "--config", str(cfg), "--out", str(out),
           "--slurm", "--slurm-tasks", "2", "--slurm-cpus", "1", *extra]
    log = tmp_path / "submit.log"
    proc = subprocess.Popen(cmd, stdout=open(log, "w"), stderr=subprocess.STDOUT, text=True)
    return proc, cmd, out, log


def _wait_running(proc, out: Path, log: Path, timeout_s: float = 300) -> str:
    """The array id, once both of its tasks have written their progress files."""
    deadline = time.time() + timeout_s
    array_id = None
    while True:
        assert proc.poll() is None, log.read_text()
        assert time.time() < deadline, f"the tasks never started: {log.read_text()}"
        found = re.search(r"submitted SLURM array job (\d+)", log.read_text())
        array_id = found.group(1) if found else None
        if array_id and all((out / "progress" / f"task-{array_id}_{i}.json").exists() for i in (0, 1)):
            return array_id
        time.sleep(0.2)


def _queued(array_id: str) -> str:
    return subprocess.run(["squeue", "--noheader", "--array", "--jobs", array_id, "--format", "%i"],
                          capture_output=True, text=True, timeout=30).stdout.strip()


def _complete_shards_only(out: Path, cfg: Path) -> list[int]:
    from xsection_toolkit.dataset_spec.config import load_config
    from xsection_toolkit.pipelines import engine, synthetic

    job = synthetic.job(load_config(cfg))()
    shards = sorted(int(p.stem.split("-")[1]) for p in (out / "shards").glob("shard-*.h5"))
    for k in shards:
        assert engine.stale_reason(job, out, k) is None, k
    assert not [p for p in out.rglob("*") if ".tmp-" in p.name], "temporary files left"
    return shards


def test_ctrl_c_cancels_the_array_and_no_result_pickle_is_loaded(cluster, tmp_path):
    import submitit.core.utils as submitit_utils

    proc, cmd, out, log = _submit(tmp_path, samples=1024)  # still rendering after the payloads' few polls
    marker = tmp_path / "payload-ran"
    array_id = None
    try:
        array_id = _wait_running(proc, out, log)
        # What anyone who can write OUT/slurm could plant where submitit writes each task's result.
        for i in (0, 1):
            path = submitit_utils.JobPaths(out / "slurm", job_id=f"{array_id}_{i}", task_id=0).result_pickle
            path.write_bytes(pickle.dumps(Payload(marker)))
        time.sleep(5)  # a few polls of the wait with the payloads in place
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
        if array_id:
            subprocess.run(["scancel", array_id], timeout=30, check=False)
    text = log.read_text()
    assert not marker.exists(), "the submitter unpickled a planted result file"
    assert rc == 130, text
    assert "Traceback" not in text and "KeyboardInterrupt" not in text, text
    assert f"interrupted by SIGINT: cancelled SLURM array job {array_id} (scancel {array_id})" in text, text
    assert _queued(array_id) == "", "the array is still queued after the run said it cancelled it"
    assert not (out / "xsection.lock").exists()
    assert len(_complete_shards_only(out, tmp_path / "c.yaml")) < 4
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["complete"] is False  # the manifest of what was kept: a rerun finishes it


def test_slurm_detach_leaves_the_array_and_its_lock_until_it_ends(cluster, tmp_path):
    # Slow renders (about 10 s a sample on one CPU): the array is still running for the refusals below.
    proc, cmd, out, log = _submit(tmp_path, "--slurm-detach", samples=1024)
    array_id = None
    try:
        array_id = _wait_running(proc, out, log)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=60)
        text = log.read_text()
        assert rc == 143, text
        assert "Traceback" not in text, text
        assert (f"SLURM array job {array_id} is left running (--slurm-detach); cancel it with: scancel {array_id}"
                in text), text
        assert _queued(array_id), "the detached array was cancelled"
        holder = json.loads((out / "xsection.lock").read_text())
        assert holder["slurm_array"] == array_id
        # While the array runs, another run on the folder is refused, local or on the cluster, naming the array.
        for again in (cmd[:8] + ["--quiet"], cmd + ["--quiet"]):
            r = subprocess.run(again, capture_output=True, text=True, timeout=120)
            assert r.returncode == 1, r.stderr
            assert f"is in use by another run: pid {holder['pid']}" in r.stderr, r.stderr
            assert f"SLURM array {array_id} still has" in r.stderr and f"scancel {array_id}" in r.stderr, r.stderr
        subprocess.run(["scancel", array_id], timeout=30, check=True)
        deadline = time.time() + 120
        while _queued(array_id):
            assert time.time() < deadline, "the cancelled array never left the queue"
            time.sleep(1)
    finally:
        if proc.poll() is None:
            proc.kill()
        if array_id:
            subprocess.run(["scancel", array_id], timeout=30, check=False)
    # Array gone, submitter gone: the lock is stale, taken over with a warning, and the rerun completes.
    r = subprocess.run(cmd[:8] + ["--quiet"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "warning:" in r.stderr and "taking over the lock of a run that is gone" in r.stderr, r.stderr
    assert f"SLURM array {array_id} has left the queue" in r.stderr, r.stderr
    report = validate_dataset(out)
    assert report.ok and report.samples == 4, report.problems


def test_a_controller_that_is_down_is_named(cluster, tmp_path):
    # The client pointed at a port where no controller listens: what sbatch sees when slurmctld is down.
    conf = tmp_path / "slurm.conf"
    lines = [ln for ln in Path("/etc/slurm/slurm.conf").read_text().splitlines()
             if not ln.startswith(("SlurmctldHost", "SlurmctldPort", "MessageTimeout"))]
    conf.write_text("\n".join(lines + ["SlurmctldHost=localhost", "SlurmctldPort=9", "MessageTimeout=2"]) + "\n")
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump(SLOW))
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "xsection_toolkit.cli", "dataset", "--config", str(cfg), "--out",
                        str(out), "--slurm", "--quiet"], capture_output=True, text=True, timeout=300,
                       env={**os.environ, "SLURM_CONF": str(conf)})
    assert r.returncode == 1, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("error: --slurm: sbatch could not submit the array job: ") and "Unable to contact slurm controller" in last, r.stderr
    assert "(is the SLURM controller up? try: sinfo)" in last and "Traceback" not in r.stderr
    assert not (out / "xsection.lock").exists()
