"""One progress source: per-process progress files, their aggregate and the one total bar."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import yaml

from xsection_toolkit.pipelines import progress

TINY = {"objects": {"type": "embedded", "names": ["sugar_box", "tuna_fish_can"]}, "views_per_object": 2,
        "samples_per_shard": 1, "image": {"width": 160, "height": 120},
        "render": {"samples": 1, "denoise": False}, "background": {"type": "procedural", "count": 2}}


def test_task_files_aggregate_into_totals_rate_eta_and_errors(tmp_path):
    a = progress.TaskProgress(tmp_path, "worker-0", total=10, shards=[0, 2], min_interval_s=0.0)
    b = progress.TaskProgress(tmp_path, "worker-1", total=6, shards=[1], min_interval_s=0.0)
    for _ in range(4):
        a.advance(1, 2)
    a.shard_done(0)
    b.advance(3, 3)
    b.fail(RuntimeError("Cycles ran out of memory\n"))
    on_disk = json.loads((tmp_path / "progress" / "worker-0.json").read_text())
    assert on_disk["done"] == 4 and on_disk["samples"] == 8 and on_disk["shards_done"] == [0]
    assert on_disk["pid"] > 0 and on_disk["host"] and on_disk["state"] == "running" and on_disk["rate"] > 0
    assert not list((tmp_path / "progress").glob(".*tmp*")), "temporary files left behind"
    total = progress.read_progress(tmp_path)
    assert (total["done"], total["total"], total["samples"]) == (7, 16, 11)
    assert total["running"] == ["worker-0"] and total["failed"] == ["worker-1"]
    assert total["last_error"] == "worker-1: RuntimeError: Cycles ran out of memory"
    # Only running tasks add to the rate; the ETA is what remains at that rate.
    assert total["rate"] == pytest.approx(on_disk["rate"], rel=0.5)
    assert total["eta_s"] == pytest.approx(9 / total["rate"])
    # A known run total (tasks that have no file yet) overrides the sum of the files.
    assert progress.read_progress(tmp_path, total=30)["total"] == 30
    progress.clear(tmp_path)
    assert progress.read_tasks(tmp_path) == []


def _run_cli(tmp_path, *args):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    return subprocess.run([sys.executable, "-m", "xsection_toolkit.cli", "dataset", "--config", str(cfg), *args],
                          capture_output=True, text=True, timeout=600)


@pytest.mark.blender
def test_two_workers_write_progress_files_and_the_cli_draws_one_total_bar(tmp_path):
    out = tmp_path / "out"
    r = _run_cli(tmp_path, "--out", str(out), "--workers", "2")
    assert r.returncode == 0, r.stderr
    tasks = {t["task"]: t for t in progress.read_tasks(out)}
    assert set(tasks) == {"worker-0", "worker-1"}
    assert sorted(tasks["worker-0"]["shards_done"] + tasks["worker-1"]["shards_done"]) == [0, 1, 2, 3]
    assert all(t["state"] == "done" and t["done"] == t["total"] == 2 for t in tasks.values())
    assert len({t["pid"] for t in tasks.values()}) == 2
    total = json.loads((out / "progress" / "total.json").read_text())
    assert (total["done"], total["total"], total["samples"]) == (4, 4, 4) and total["failed"] == []
    # One bar, the total: no per-worker bars, and it reached 4/4.
    assert "worker 1" not in r.stderr and "rendering" in r.stderr
    assert "4/4" in r.stderr


@pytest.mark.blender
def test_quiet_single_process_run_still_writes_the_progress_files(tmp_path):
    out = tmp_path / "out"
    r = _run_cli(tmp_path, "--out", str(out), "--quiet", "--shards", "1")
    assert r.returncode == 0, r.stderr
    assert "rendering" not in r.stderr
    (local,) = progress.read_tasks(out)
    assert local["task"] == "local" and local["state"] == "done" and local["shards_done"] == [1]
    assert json.loads((out / "progress" / "total.json").read_text())["done"] == 1
