"""Batch rendering on a real SLURM cluster, of both kinds: with job accounting (slurmdbd) and without.

scripts/slurm-up.sh starts either kind; the ``cluster`` fixture switches the running cluster to each in turn (once
per kind for the whole module) and leaves it without accounting, the kind .ci/run starts.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml

from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.pipelines.engine import slurm_task_states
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
        task0 = out / "progress" / "task-0.json"
        while not task0.exists() or array_id is None:
            assert proc.poll() is None, (tmp_path / "submit.log").read_text()
            assert time.time() < deadline, "task 0 never started"
            found = re.search(r"submitted SLURM array job (\d+)", (tmp_path / "submit.log").read_text())
            array_id = found.group(1) if found else None
            time.sleep(0.2)
        assert json.loads(task0.read_text())["host"]
        subprocess.run(["scancel", "--signal=KILL", f"{array_id}_0"], check=True, timeout=30)
        killed_at = time.time()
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
    assert f"task {array_id}_0: " in text and "without a result" in text, text
    if cluster == "accounting":
        # The state comes from sacct: SLURM records a job signalled with SIGKILL as CANCELLED (by the uid that sent it).
        assert re.search(rf"task {array_id}_0: ended (CANCELLED( by \d+)?|FAILED) without a result", text), text
        assert "keeps no job accounting" not in text, text
    else:
        assert f"task {array_id}_0: left the queue without a result" in text and "keeps no job accounting" in text, text
    assert f"task {array_id}_1" not in text, "task 1 finished and must not be reported"
    missing = re.search(r"shards missing: ([\d, ]+)", text).group(1)
    missing = {int(k) for k in missing.split(",")}
    done = {int(p.stem.split("-")[1]) for p in (out / "shards").glob("shard-*.h5")}
    assert 2 in missing and missing <= {0, 2} and missing == set(range(3)) - done, (missing, done)
    assert "finish them with the same command: xsection dataset --config" in text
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
