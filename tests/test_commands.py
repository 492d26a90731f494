"""The commands end to end: small real runs of ``xsection <command>`` as a user types them, checked on what they write.

One tiny analytic shard dataset (module fixture) feeds ``train``, ``eval`` and ``preview``; one tiny rendered
tabletop sequence feeds ``predict`` and ``fuse``; ``dataset-ycbv --fixture`` writes and converts its own fixture.
Sizes are the smallest that still exercise each command (a few training steps, a few frames at 160x120).
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import require
from PIL import Image

from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.pipelines.validate import validate_dataset
from xsection_toolkit.trainer.toydata import write_toy_dataset

pytestmark = [pytest.mark.blender, pytest.mark.torch, pytest.mark.slow]


def xsection(*args, timeout=600) -> subprocess.CompletedProcess:
    r = subprocess.run([sys.executable, "-m", "xsection_toolkit.cli", *map(str, args)], capture_output=True, text=True,
                       timeout=timeout)
    assert r.returncode == 0, f"xsection {' '.join(map(str, args))} exited {r.returncode}:\n{r.stdout}\n{r.stderr}"
    return r


def png_shape(path: Path) -> tuple:
    with Image.open(path) as im:
        return np.asarray(im).shape


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    return write_toy_dataset(tmp_path_factory.mktemp("toy") / "ds", num_shards=1, per_shard=8, val_every=2)


@pytest.fixture(scope="module")
def run_dir(toy, tmp_path_factory) -> Path:
    require("torch")
    out = tmp_path_factory.mktemp("run") / "run"
    r = xsection("train", "--data", toy, "--out", out, "--backbone", "resnet18", "--pretrained", "none",
                 "--epochs", 2, "--batch-size", 2, "--steps-per-epoch", 2, "--val-batches", 1, "--workers", 0,
                 "--device", "cpu", "--threads", 1, "--no-progress", "--lr", "1e-3")
    return out, r


@pytest.fixture(scope="module")
def sequence(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("seq") / "seq"
    xsection("tabletop", "--out", out, "--objects", "tomato_soup_can", "cracker_box", "--frames", 3, "--width", 160,
             "--height", 120, "--no-rgb", "--quiet")
    return out


@pytest.fixture(scope="module")
def predictions(run_dir, sequence, tmp_path_factory) -> Path:
    out, _ = run_dir
    pred = tmp_path_factory.mktemp("pred") / "pred"
    xsection("predict", "--checkpoint", out / "best.pt", "--frames", sequence / "frames", "--out", pred,
             "--device", "cpu", "--no-progress")
    return pred


def test_train_writes_checkpoints_metrics_and_curves(run_dir):
    torch = require("torch")
    out, _ = run_dir
    assert {"last.pt", "best.pt", "metrics.csv", "curves.png", "config.json"} <= {p.name for p in out.iterdir()}
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    assert len(rows) == 2 and [int(float(r["epoch"])) for r in rows] == [1, 2], rows
    for r in rows:
        assert all(np.isfinite(float(v)) for k, v in r.items() if v and k != "epoch"), r
    config = json.loads((out / "config.json").read_text())
    assert config["backbone"] == "resnet18" and config["epochs"] == 2 and config["batch_size"] == 2
    ckpt = torch.load(out / "last.pt", map_location="cpu", weights_only=True)
    state = ckpt.get("model") or ckpt.get("state_dict") or ckpt.get("model_state")
    assert state, sorted(ckpt)
    assert all(torch.isfinite(v).all() for v in state.values() if v.is_floating_point())
    assert png_shape(out / "curves.png")[0] > 100


def test_eval_writes_the_table_and_the_grid(run_dir, toy, tmp_path):
    out, _ = run_dir
    r = xsection("eval", "--checkpoint", out / "best.pt", "--data", toy, "--workers", 0, "--device", "cpu",
                 "--batch-size", 2, "--out-json", tmp_path / "e.json", "--out-png", tmp_path / "e.png", "--samples", 2,
                 "--no-progress")
    result = json.loads((tmp_path / "e.json").read_text())
    cols = result["columns"]
    model = next(k for k in cols if k != "Baseline")
    assert model == "X-Section resnet18 DS" and result["split"] == "val"
    assert result["pixels"] > 1000  # 4 val crops of 128x96 with an ellipsoid each
    for metrics in cols.values():
        assert all(np.isfinite(metrics[k]) and metrics[k] >= 0 for k in ("abs_rel", "sq_rel", "rmse", "rmse_log"))
    # The baseline is the stored train-split mean: an exact, known value on the toy data, so its error is positive.
    assert 0 < cols["Baseline"]["abs_rel"] < 5 and result["baseline_thickness_m"] > 0.01
    assert result["table"] in r.stdout  # the same table is printed
    assert len(png_shape(tmp_path / "e.png")) == 3


def test_tabletop_writes_frames_with_ground_truth(sequence):
    desc = json.loads((sequence / "sequence.json").read_text())
    frames = sorted((sequence / "frames").glob("*.npz"))
    assert [p.name for p in frames] == ["000000.npz", "000001.npz", "000002.npz"]
    ids = [o["instance"] for o in desc["objects"]]
    assert len(ids) == 2
    with np.load(frames[1]) as z:
        assert z["depth"].shape == (120, 160) and z["depth"].dtype == np.float32
        assert z["thickness"].shape == (120, 160) and z["instance"].shape == (120, 160)
        on = np.isin(z["instance"], ids)
        assert on.sum() > 200 and set(np.unique(z["instance"][on])) == set(ids)
        # Objects of a few cm: positive thickness on them, within their size.
        assert np.median(z["thickness"][on]) > 0.01 and z["thickness"].max() < 0.3
        assert np.all(z["depth"][on] > 0.1) and z["K"].shape == (3, 3)


def test_predict_writes_full_frame_thickness_inside_the_masks(run_dir, sequence, predictions):
    out, _ = run_dir
    pred = predictions
    written = sorted(p.name for p in pred.glob("*.npz"))
    assert written == ["000000.npz", "000001.npz", "000002.npz"]
    with np.load(pred / "000001.npz") as z, np.load(sequence / "frames" / "000001.npz") as f:
        t, owner = z["thickness"], z["instance"]
        assert t.shape == (120, 160) and t.dtype == np.float32 and np.all(np.isfinite(t)) and t.min() >= 0
        assert len(z["ids"]) >= 2 and z["boxes"].shape == (len(z["ids"]), 4)
        assert np.all(t[owner == 0] == 0)  # pasted back inside the masks only
        assert np.all(np.isin(owner[owner > 0], f["instance"][owner > 0]))
        assert (t > 0).sum() > 100
        # The command writes what the library computes for the same checkpoint and frame.
        torch = require("torch")
        from xsection_toolkit.trainer.checkpoint import load_model
        from xsection_toolkit.trainer.predict import masks_from_instance, predict_frame

        model, ckpt = load_model(out / "best.pt", torch.device("cpu"))
        want = predict_frame(model, None, f["depth"], masks_from_instance(f["instance"]), device=torch.device("cpu"),
                             margin=float(ckpt.get("crop_margin", 1.0)))
        np.testing.assert_allclose(t, want.thickness, atol=1e-6)
        np.testing.assert_array_equal(owner, want.owner)


def test_fuse_writes_the_report_with_all_three_sources(sequence, predictions, tmp_path):
    report = tmp_path / "fuse"
    r = xsection("fuse", "--sequence", sequence, "--predictions", predictions, "--out", report, "--frames", 3,
                 "--voxel-size", 0.008, "--quiet")
    summary = json.loads((report / "summary.json").read_text())
    assert summary["frames"] == 3
    table = summary["table"]
    assert set(table) == {"DF", "Ours (GT thickness)", "Ours (predicted)"}
    for m in table.values():
        assert all(0.0 <= m[k] <= 1.0 for k in ("iou", "precision", "recall")), table
    # Ground-truth thickness fills the unseen backs: more of the objects than depth alone, at any size.
    assert table["Ours (GT thickness)"]["iou"] > table["DF"]["iou"], table
    assert "Ours (predicted)" in (report / "report.md").read_text() and "DF" in r.stdout
    assert png_shape(report / "curves_predicted.png")[0] > 100


def test_dataset_ycbv_fixture_writes_valid_real_shards(tmp_path):
    out = tmp_path / "ds"
    r = xsection("dataset-ycbv", "--fixture", tmp_path / "fixture", "--out", out, "--videos", 1,
                 "--frames-per-video", 2, "--quiet")
    assert "wrote a YCB-Video fixture" in r.stdout
    assert (tmp_path / "fixture" / "data" / "0001").is_dir()
    report = validate_dataset(out)
    assert report.ok and report.samples > 0, report.problems
    manifest = spec.read_manifest(out)
    assert manifest["source"] == "real" and manifest["num_samples"] == report.samples
    with h5py.File(spec.shard_paths(out)[0], "r") as h5:
        assert h5["depth"].shape[1:] == (manifest["crop_height"], manifest["crop_width"])
        assert set(h5["sequence"][()]) == {1} and h5["thickness"][()].max() > 0.005
        assert np.all(np.isfinite(h5["align_median_m"][()]))  # real data: alignment measured on every crop


def test_preview_writes_a_contact_sheet_and_stats(toy, tmp_path):
    out = tmp_path / "prev"
    xsection("preview", toy, "--count", 4, "--out", out)
    assert len(png_shape(out / "contact_sheet.png")) == 3
    assert len(png_shape(out / "thickness_histogram.png")) == 3
    stats = json.loads((out / "stats.json").read_text())
    assert stats["samples_per_object"] == {"ellipsoid": 8} and stats["samples_per_split"] == {"train": 4, "val": 4}
    assert stats["object_pixels"] > 1000 and sum(stats["thickness_histogram"]) == stats["object_pixels"]
    assert 10 < stats["mean_thickness_mm"] < 250  # ellipsoid semi-axes 3-11 cm
