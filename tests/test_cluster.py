"""Batch rendering on a real SLURM cluster (started by .ci/run with scripts/slurm-up.sh)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest
import yaml

from xsection_toolkit.pipelines.validate import validate_dataset

pytestmark = [pytest.mark.blender, pytest.mark.slurm]


def slurm_up() -> bool:
    if shutil.which("sinfo") is None:
        return False
    r = subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True)
    return r.returncode == 0 and any(s in r.stdout for s in ("idle", "mixed", "alloc"))


def test_slurm_array_job_renders_the_same_shards_as_a_local_run(tmp_path):
    if not slurm_up():
        if os.environ.get("XSECTION_REQUIRE_SLURM") == "1":
            pytest.fail("XSECTION_REQUIRE_SLURM=1 but no SLURM cluster answers")
        pytest.skip("no SLURM cluster answers (start one with scripts/slurm-up.sh; CI does)")
    cfg = tmp_path / "c.yaml"
    cfg.write_text(yaml.safe_dump({"objects": {"type": "embedded", "names": ["sugar_box", "tuna_fish_can"]},
                                   "views_per_object": 3, "samples_per_shard": 2, "image": {"width": 320, "height": 240},
                                   "render": {"samples": 2, "denoise": False}, "background": {"type": "procedural", "count": 3}}))
    def run(*a):
        return subprocess.run([sys.executable, "-m", "xsection_toolkit.cli", "dataset", "--config", str(cfg), *a],
                              capture_output=True, text=True, timeout=600)
    r = run("--out", str(tmp_path / "cluster"), "--slurm", "--slurm-tasks", "2", "--slurm-cpus", "1", "--quiet")
    assert r.returncode == 0, r.stderr
    assert "submitted SLURM array job" in r.stderr
    report = validate_dataset(tmp_path / "cluster")
    assert report.ok and report.samples == 6 and report.shards == 3, report.problems
    assert list((tmp_path / "cluster" / "slurm").glob("*_log.out")), "submitit logs missing"
    r = run("--out", str(tmp_path / "local"), "--shards", "2", "--quiet")
    assert r.returncode == 0, r.stderr
    with h5py.File(tmp_path / "cluster" / "shards" / "shard-00002.h5") as a, h5py.File(tmp_path / "local" / "shards" / "shard-00002.h5") as b:
        for f in ("depth", "mask", "thickness", "crop_box"):
            np.testing.assert_array_equal(a[f][()], b[f][()], err_msg=f)
