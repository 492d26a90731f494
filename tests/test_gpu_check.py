"""scripts/gpu-check: the results file has every step, with numbers from a dry run and notes where out of budget."""

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "gpu-check"
SECTIONS = ("render", "training", "learning", "fusion")


def run(out: Path, *args: str, timeout: float) -> dict:
    proc = subprocess.run([sys.executable, str(SCRIPT), "--out", str(out), *args], capture_output=True, text=True,
                          timeout=timeout, cwd=str(ROOT))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (out / "results.md").read_text().startswith("# GPU check")
    res = json.loads((out / "results.json").read_text())
    assert res["dry_run"] is True
    assert res["machine"]["cpu"] and res["machine"]["cores"] >= 1 and res["machine"]["gpu"]
    assert res["date"] and res["command"].startswith("scripts/gpu-check") and "--dry-run" in res["command"]
    assert set(res["sections"]) == set(SECTIONS)
    return res


def number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and x > 0


def test_a_budget_too_small_skips_every_step_with_a_note(tmp_path):
    res = run(tmp_path, "--dry-run", "--budget-s", "1", timeout=60)
    for name in SECTIONS:
        sec = res["sections"][name]
        assert sec["status"] == "skipped" and "out of budget" in sec["note"], (name, sec)
    assert res["wall_s"] < 30


@pytest.mark.slow
@pytest.mark.blender  # in subprocesses, which tests/conftest.py cannot see
@pytest.mark.torch
@pytest.mark.train
def test_the_dry_run_reports_every_step_with_numbers(tmp_path):
    res = run(tmp_path, "--dry-run", timeout=400)
    secs = res["sections"]
    for name in SECTIONS:
        assert secs[name]["status"] == "ok", (name, secs[name])
        assert number(secs[name]["seconds"])

    render = secs["render"]["devices"]
    assert set(render) == {"cpu", "cuda", "optix"}
    cpu = render["cpu"]
    assert cpu["render_device"]["type"] == "CPU"
    assert number(cpu["crops_per_s"]) and number(cpu["psnr_vs_reference_db"]) and cpu["crops"] >= 2
    assert cpu["thickness_mean_abs_diff_mm_vs_cpu"] == 0.0
    for gpu in ("cuda", "optix"):
        e = render[gpu]
        # A GPU is "absent" with Cycles' reason where there is none, and measured like the CPU where there is one.
        assert (e["status"] == "absent" and gpu.upper() in e["reason"]) or \
            (e["status"] == "ok" and number(e["crops_per_s"]) and number(e["psnr_vs_cpu_db"])), (gpu, e)

    training = secs["training"]["devices"]
    assert number(training["cpu"]["steps_per_s"]) and training["cpu"]["steps"] == 3
    assert training["cuda"]["status"] in ("absent", "ok")
    assert training["cuda"]["status"] == "ok" or "torch.cuda.is_available()" in training["cuda"]["reason"]

    learning = secs["learning"]
    assert learning["runs"], learning
    for run_ in learning["runs"].values():
        for split in ("val", "test_objects"):
            assert number(run_[split]["rmse_ratio"]) and number(run_[split]["baseline_rmse_m"]), (split, run_)

    fusion = secs["fusion"]["methods"]
    assert set(fusion) == {"thickness", "DF"}
    assert all(number(e["frames_per_s"]) and e["frames_timed"] >= 2 for e in fusion.values())
    assert res["wall_s"] < res["budget_s"]
