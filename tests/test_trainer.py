"""Trainer tests (CPU only): architecture, metrics, preprocessing, data loading, training, resume, eval, predict.

Datasets are real shard folders written with ``xsection_toolkit.dataset_spec.shards.write_shard`` from analytic ellipsoid crops
(``xsection_toolkit.trainer.toydata``), so thickness ground truth is exact.
"""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
from conftest import require  # noqa: E402 - skips here, fails in CI (XSECTION_REQUIRE_ALL) without torch

torch = require("torch", "pip install -e '.[train]'")
require("torchvision", "pip install -e '.[train]'")

from xsection_toolkit.trainer import checkpoint as ckpt_io  # noqa: E402
from xsection_toolkit.trainer.data import EpochBatchSampler, ShardDataset, concat, make_loader  # noqa: E402
from xsection_toolkit.trainer.metrics import ThicknessMetrics, format_table, masked_l2, thickness_metrics  # noqa: E402
from xsection_toolkit.trainer.model import XSectionNet  # noqa: E402
from xsection_toolkit.trainer.predict import predict_frame  # noqa: E402
from xsection_toolkit.trainer.preprocess import (  # noqa: E402
    DEPTH_SCALE,
    SCALE_DEPTH_CLIP,
    SCALE_UNIT_PX,
    centre_depth,
    inpaint_depth,
    pixel_size_m,
    preprocess,
)
from xsection_toolkit.trainer.toydata import write_toy_dataset  # noqa: E402
from xsection_toolkit.trainer.train import TrainConfig, seed_everything, train, validate  # noqa: E402

pytestmark = pytest.mark.torch


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One intra-op thread: on a shared 2-core machine two OpenMP threads spin-wait for each other whenever
    another process holds a core (measured: the overfit run took 248 s with 2 threads at load 3.6, 24 s with 1)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    """Two folders with the same 16 crops (2 shards x 8): one all 'train', one all 'val'; and a mixed one."""
    root = tmp_path_factory.mktemp("toy")
    return {"train": write_toy_dataset(root / "train", 2, 8, split="train"),
            "val": write_toy_dataset(root / "val", 2, 8, split="val"),
            "mixed": write_toy_dataset(root / "mixed", 2, 10, val_every=5, seed=3)}


# -- architecture ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("backbone, width", [("resnet18", 512), ("resnet34", 512), ("resnet50", 2048), ("resnet101", 2048)])
def test_architecture_shapes(backbone, width):
    model = XSectionNet(backbone, "ds", pretrained=None).eval()
    x = torch.randn(1, 2, 96, 128)
    with torch.no_grad():
        code, y = model.encode(x), model(x)
    assert code.shape == (1, width, 3, 4)
    assert y.shape == (1, 1, 96, 128) and y.dtype == torch.float32
    assert not hasattr(model.encoder, "fc") and len(model.decoder) == 5
    assert isinstance(model.decoder[-1].conv2, torch.nn.Conv2d) and model.decoder[-1].conv2.out_channels == 1
    assert model.decoder[-1].linear_out and not model.decoder[0].linear_out


def test_rgbd_blend_layer_and_linear_output():
    model = XSectionNet("resnet18", "rgbd", pretrained=None).eval()
    assert model.blend.in_channels == 4 and model.blend.out_channels == 3
    assert XSectionNet("resnet18", "ds", pretrained=None).blend.in_channels == 2
    # A linear last layer can output negative values; a ReLU one could not.
    with torch.no_grad():
        model.decoder[-1].conv2.bias.fill_(-1.0)
        assert (model(torch.randn(1, 4, 96, 128)) < 0).any()
        assert model(torch.randn(1, 4, 90, 128)).shape == (1, 1, 90, 128)  # padded to 96 x 128 and cut back


def test_pretrained_never_downloads(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "empty-hub"))
    with pytest.warns(UserWarning, match="random initialisation"):
        model = XSectionNet("resnet18", "ds", pretrained="imagenet")
    assert model.weights_source == "random"
    # A local torchvision state dict is loaded into the encoder (the classifier is ignored).
    import torchvision

    ref = torchvision.models.resnet18(weights=None)
    path = tmp_path / "r18.pth"
    torch.save(ref.state_dict(), path)
    model = XSectionNet("resnet18", "ds", pretrained=str(path))
    assert model.weights_source == str(path)
    assert torch.equal(model.encoder[0].weight, ref.conv1.weight)
    assert torch.equal(model.encoder[7][1].conv2.weight, ref.layer4[1].conv2.weight)
    with pytest.warns(UserWarning, match="not found"):
        XSectionNet("resnet18", "ds", pretrained=str(tmp_path / "missing.pth"))


# -- metrics and loss --------------------------------------------------------------------------------------
def test_metrics_by_hand():
    t = np.array([0.1, 0.2, 0.4, 0.0, 0.5], np.float32)   # pixel 3: t = 0 (excluded); pixel 4: off the mask
    p = np.array([0.1, 0.1, 0.8, 0.3, 0.0], np.float32)
    m = np.array([1, 1, 1, 1, 0], np.uint8)
    got = thickness_metrics(t, p, m)
    assert got["pixels"] == 3
    assert got["abs_rel"] == pytest.approx((0 + 0.1 / 0.2 + 0.4 / 0.4) / 3)                 # 0.5
    assert got["sq_rel"] == pytest.approx((0 + 0.01 / 0.2 + 0.16 / 0.4) / 3)                # 0.15
    assert got["rmse"] == pytest.approx(math.sqrt((0 + 0.01 + 0.16) / 3))
    assert got["rmse_log"] == pytest.approx(math.log(2) * math.sqrt(2 / 3))


def test_metrics_pooled_and_clamped():
    acc = ThicknessMetrics()
    acc.update(np.array([0.1]), np.array([0.2]), np.array([1]))                 # |d|/t = 1
    acc.update(np.array([0.1, 0.1, 0.1]), np.array([0.1, 0.1, 0.1]), np.ones(3))  # 0, 0, 0
    assert acc.compute()["abs_rel"] == pytest.approx(1 / 4)   # pooled over 4 pixels, not (1 + 0) / 2 per image
    # Negative predictions count as 0; the log uses the 1e-4 m floor.
    got = thickness_metrics(np.array([0.1]), np.array([-0.5]), np.array([1]))
    assert got["abs_rel"] == pytest.approx(1.0) and got["rmse"] == pytest.approx(0.1)
    assert got["rmse_log"] == pytest.approx(abs(math.log(0.1) - math.log(1e-4)))
    assert math.isnan(thickness_metrics(np.zeros(2), np.zeros(2), np.ones(2))["abs_rel"])


def test_masked_l2_by_hand():
    pred = torch.tensor([1.0, 2.0, 3.0, 10.0]).view(1, 1, 2, 2)
    target = torch.tensor([1.0, 1.0, 1.0, 0.0]).view(1, 1, 2, 2)
    mask = torch.tensor([1, 1, 1, 0], dtype=torch.uint8).view(1, 1, 2, 2)
    assert float(masked_l2(pred, target, mask)) == pytest.approx((0 + 1 + 4) / 3)   # background ignored


def test_table_layout():
    cols = {"Baseline": dict(abs_rel=96.044, sq_rel=4.074, rmse=0.026, rmse_log=1.545),
            "Model": dict(abs_rel=3.896, sq_rel=0.045, rmse=0.013, rmse_log=0.671)}
    lines = format_table(cols).splitlines()
    assert lines[0].split() == ["Baseline", "Model"]
    assert [ln.rsplit(None, 2)[0] for ln in lines[1:]] == ["absolute relative difference", "sqr relative difference",
                                                          "RMSE (linear)", "RMSE (log)"]
    assert lines[1].split()[-2:] == ["96.044", "3.896"]


# -- preprocessing -----------------------------------------------------------------------------------------
def test_preprocess_means_by_hand():
    depth = np.array([[1.0, 1.2, 2.0],
                      [0.0, 1.4, 3.0]], np.float32)      # (1, 0) is missing
    mask = np.array([[1, 1, 0],
                     [1, 1, 0]], np.uint8)
    # object: mean of 1.0, 1.2, 1.4 = 1.2 (the hole is left out); background: mean of 2, 3 = 2.5
    want = np.array([[-0.2, 0.0, -0.5],
                     [0.0, 0.2, 0.5]], np.float32)
    np.testing.assert_allclose(centre_depth(depth, mask), want, atol=1e-6)
    x = preprocess(depth, mask, inputs="ds")
    assert x.shape == (2, 2, 3) and x.dtype == np.float32
    np.testing.assert_allclose(x[0], want * DEPTH_SCALE, atol=1e-5)           # network units: decimetres
    np.testing.assert_array_equal(x[1], mask)
    rgb = np.full((2, 3, 3), 255, np.uint8)
    rgb[0, 0] = (0, 51, 102)
    x = preprocess(depth, mask, rgb, inputs="rgbd")
    assert x.shape == (4, 2, 3)
    np.testing.assert_allclose(x[:3, 0, 0], [0.0, 0.2, 0.4], atol=1e-6)
    np.testing.assert_allclose(x[3], want * DEPTH_SCALE, atol=1e-5)
    # Batched input gives the per-sample results.
    b = preprocess(np.stack([depth, depth[::-1]]), np.stack([mask, mask[::-1]]), inputs="ds")
    np.testing.assert_allclose(b[1], preprocess(depth[::-1], mask[::-1]), atol=1e-6)


def test_inpaint_fills_holes():
    depth = np.tile(np.linspace(1.0, 2.0, 32, dtype=np.float32), (24, 1))
    holed = depth.copy()
    holed[10:13, 10:13] = 0
    filled = inpaint_depth(holed)
    assert (filled > 0).all() and filled.dtype == np.float32
    np.testing.assert_allclose(filled[10:13, 10:13], depth[10:13, 10:13], atol=0.03)
    np.testing.assert_array_equal(filled[holed > 0], holed[holed > 0])
    x = preprocess(holed, np.zeros_like(holed, np.uint8), inpaint=True)
    assert abs(x[0][11, 11] / DEPTH_SCALE - (depth[11, 11] - depth.mean())) < 0.005


def test_inpaint_fills_an_object_hole_from_the_object_and_a_wall_hole_from_the_wall():
    """A sensor's holes at an object's rim: filled from both sides they would take the wall's depth, 1 m away."""
    depth = np.full((40, 48), 2.0, np.float32)        # a wall at 2 m
    mask = np.zeros((40, 48), bool)
    mask[10:30, 12:36] = True
    depth[10:30, 12:36] = 1.0 + 0.01 * np.arange(24, dtype=np.float32)[None, :]  # an object at 1.00-1.23 m
    holed = depth.copy()
    holed[10:30, 12:15] = 0                           # its left rim, against the wall
    holed[12:16, 38:42] = 0                           # a hole in the wall beside it
    filled = inpaint_depth(holed, mask)
    rim = filled[10:30, 12:15]
    assert rim.min() > 0.99 and rim.max() < 1.05      # the object's depth, not the wall's
    np.testing.assert_allclose(filled[12:16, 38:42], 2.0, atol=1e-3)
    np.testing.assert_array_equal(filled[holed > 0], holed[holed > 0])
    blind = inpaint_depth(holed)                      # no mask: the rim takes the wall's depth in part
    assert blind[10:30, 12].mean() > 1.2
    # Through preprocess (the eval path): the object's centred relief stays within its own range.
    x = preprocess(holed, mask.astype(np.uint8), inpaint=True)
    assert np.abs(x[0][mask]).max() / DEPTH_SCALE < 0.13
    # A region without one valid pixel keeps its holes; shapes must agree.
    none_left = holed.copy()
    none_left[mask] = 0
    assert (inpaint_depth(none_left, mask)[mask] == 0).all()
    with pytest.raises(ValueError, match="mask has shape"):
        inpaint_depth(holed, mask[:-1])
    # Object ids: two touching objects, 0.5 m apart, each filled from its own depth; a wall pixel inside an
    # object's silhouette (a sensor's lateral error) is filled as a hole of that object.
    two = np.full((40, 48), 2.0, np.float32)
    ids = np.zeros((40, 48), np.int32)
    ids[10:30, 8:24], ids[10:30, 24:40] = 3, 7
    two[ids == 3], two[ids == 7] = 1.0, 1.5
    two[18:22, 22:26] = 0                             # a hole across their boundary
    two[12, 30] = 2.0                                 # the wall's depth on object 7
    filled = inpaint_depth(two, ids)
    np.testing.assert_allclose(filled[18:22, 22:24], 1.0, atol=1e-3)
    np.testing.assert_allclose(filled[18:22, 24:26], 1.5, atol=1e-3)
    assert abs(filled[12, 30] - 1.5) < 1e-3


# -- data --------------------------------------------------------------------------------------------------
def test_dataset_items_and_splits(toy):
    ds = ShardDataset(toy["mixed"], "train")
    assert len(ds) == 16 and len(ShardDataset(toy["mixed"], "val")) == 4
    assert ds._handles == {}                                  # nothing opened in __init__
    x, t, m = ds[3]
    assert x.shape == (2, 96, 128) and x.dtype == torch.float32
    assert t.shape == (1, 96, 128) and m.shape == (1, 96, 128)
    assert float(t[m == 0].abs().max()) == 0 and float(t[m == 1].min()) >= 0
    both = concat([toy["train"], toy["mixed"]], "train", "rgbd")
    assert len(both) == 16 + 16 and both[20][0].shape == (4, 96, 128)
    torch.testing.assert_close(both[16 + 3][2], m)
    assert ShardDataset(toy["mixed"], "train").mean_object_thickness() > 0.01


def test_dataloader_two_workers(toy):
    ds = ShardDataset(toy["mixed"], "train", "rgbd")
    sampler = EpochBatchSampler(len(ds), 5, seed=1, epoch=0)
    ref = [b for b in make_loader(ds, sampler, num_workers=0)]
    ds.close()
    got = [b for b in make_loader(ds, sampler, num_workers=2)]
    assert ds._handles == {}        # the workers opened their own files; the parent holds none
    assert len(got) == len(ref) == 4
    for a, b in zip(ref, got):
        for u, v in zip(a, b):
            torch.testing.assert_close(u, v, rtol=0, atol=0)


def test_batch_sampler_is_a_function_of_seed_and_epoch():
    a = list(EpochBatchSampler(23, 5, seed=7, epoch=2))
    assert sorted(i for b in a for i in b) == list(range(23)) and len(a) == 5
    assert a == list(EpochBatchSampler(23, 5, seed=7, epoch=2))
    assert a != list(EpochBatchSampler(23, 5, seed=7, epoch=3))
    assert list(EpochBatchSampler(23, 5, seed=7, epoch=2, start_batch=3)) == a[3:]
    assert len(EpochBatchSampler(23, 5, max_batches=2)) == 2
    blocked = EpochBatchSampler(23, 5, seed=7, epoch=2, block=4).order()
    assert sorted(blocked) == list(range(23)) and (np.diff(blocked) == 1).sum() >= 23 - 7   # <= 7 blocks


def test_read_raw_keeps_the_requested_order(toy):
    ds = ShardDataset(toy["mixed"], "train", "rgbd")
    idx = [9, 2, 3, 4, 15, 10, 11, 0]          # runs within and across shards, out of order
    batch = ds.read_raw(idx)
    for k, i in enumerate(idx):
        one = ds.read_raw([i])
        for name in batch:
            np.testing.assert_array_equal(batch[name][k], one[name][0])


# -- training ----------------------------------------------------------------------------------------------
def _cfg(toy, out, **kw):
    base = dict(data=[str(toy["train"])], val_data=[str(toy["val"])], out=str(out), backbone="resnet18",
                inputs="ds", pretrained=None, epochs=1000, batch_size=4, lr=5e-4, num_workers=0, progress=False)
    return TrainConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def trained(toy, tmp_path_factory):
    """A tiny overfitting run (test-only lr 5e-4 instead of the paper's 1e-5), and the loss before training."""
    out = tmp_path_factory.mktemp("run")
    seed_everything(0)
    fresh = XSectionNet("resnet18", "ds", pretrained=None)        # what train() builds first with seed 0
    v0 = validate(fresh, make_loader(ShardDataset(toy["val"], "val"), batch_size=16, num_workers=0),
                  torch.device("cpu"))["loss"]
    summary = train(_cfg(toy, out, max_steps=60))
    return {"out": out, "v0": v0, "summary": summary}


def test_training_overfits_tiny_set(trained):
    s, out = trained["summary"], trained["out"]
    assert s["step"] == 60
    assert s["best_val_loss"] <= trained["v0"] / 10, (trained["v0"], s["best_val_loss"])
    rows = (out / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("epoch,step,train_loss,val_loss,val_abs_rel") and len(rows) == 1 + 15
    png = cv2.imread(str(out / "curves.png"))
    assert png is not None and png.shape[0] > 100
    for name in ("last.pt", "best.pt", "config.json"):
        assert (out / name).is_file()
    ck = ckpt_io.load(out / "best.pt")
    assert ck["best_val_loss"] == s["best_val_loss"] and ck["model_config"]["backbone"] == "resnet18"
    assert ck["train_mean_thickness"] == pytest.approx(ShardDataset(ck["config"]["data"], "train").mean_object_thickness())


def test_resume_matches_uninterrupted_run(toy, tmp_path):
    full = train(_cfg(toy, tmp_path / "full", max_steps=6))
    train(_cfg(toy, tmp_path / "cut", max_steps=3))                  # stops mid-epoch (4 steps per epoch)
    part = ckpt_io.load(tmp_path / "cut" / "last.pt")
    assert (part["epoch"], part["batch_in_epoch"], part["step"]) == (0, 3, 3)
    with pytest.raises(FileExistsError):
        train(_cfg(toy, tmp_path / "cut", max_steps=6))
    resumed = train(_cfg(toy, tmp_path / "cut", max_steps=6), resume=True)
    assert resumed["step"] == full["step"] == 6
    a = ckpt_io.load(tmp_path / "full" / "last.pt")
    b = ckpt_io.load(tmp_path / "cut" / "last.pt")
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    assert resumed["val"]["loss"] == full["val"]["loss"]
    steps = [ln.split(",")[1] for ln in (tmp_path / "cut" / "metrics.csv").read_text().splitlines()[1:]]
    assert steps == ["3", "4", "6"]


def test_fine_tune_from_checkpoint(toy, trained, tmp_path):
    # Also the one training run through 2 DataLoader workers.
    s = train(_cfg(toy, tmp_path / "ft", backbone=None, inputs=None, init_from=str(trained["out"] / "best.pt"),
                   max_steps=1, lr=1e-6, num_workers=2))
    ck = ckpt_io.load(tmp_path / "ft" / "last.pt")
    assert ck["model_config"]["backbone"] == "resnet18" and s["step"] == 1
    with pytest.raises(ValueError, match="backbone"):
        train(_cfg(toy, tmp_path / "ft2", backbone="resnet50", init_from=str(trained["out"] / "best.pt"), max_steps=1))


def test_no_val_split_warns_and_best_follows_last(toy, tmp_path):
    with pytest.warns(UserWarning, match="no samples in the 'val' split"):
        s = train(_cfg(toy, tmp_path / "nv", val_data=None, max_steps=1))
    assert s["best"] and (tmp_path / "nv" / "best.pt").is_file() and math.isnan(s["val"]["loss"])


def test_config_file_and_cli_flags(toy, tmp_path):
    import argparse

    from xsection_toolkit.trainer.cli import train_add_arguments, train_config_from_args

    cfg_file = tmp_path / "c.yaml"
    cfg_file.write_text(f"data: {toy['train']}\nepochs: 3\nlr: 0.001\nbackbone: resnet18\n")
    p = argparse.ArgumentParser()
    train_add_arguments(p)
    cfg = train_config_from_args(p.parse_args(["--config", str(cfg_file), "--lr", "0.01", "--no-amp",
                                               "--pretrained", "none"]))
    assert (cfg.data, cfg.epochs, cfg.lr, cfg.backbone, cfg.amp, cfg.batch_size) == ([str(toy["train"])], 3, 0.01,
                                                                                      "resnet18", False, 50)
    assert cfg.pretrained == "none"
    defaults = train_config_from_args(p.parse_args(["--data", "x"]))
    assert (defaults.epochs, defaults.lr, defaults.batch_size) == (40, 1e-5, 50)
    with pytest.raises(ValueError, match="unknown field"):
        TrainConfig.from_dict({"data": ["x"], "epoch": 3})


# -- evaluation --------------------------------------------------------------------------------------------
def test_eval_cli_table_json_png(toy, trained, tmp_path, capsys):
    import argparse

    from xsection_toolkit.trainer.cli import evaluate_add_arguments, evaluate_run

    p = argparse.ArgumentParser()
    evaluate_add_arguments(p)
    args = p.parse_args(["--checkpoint", str(trained["out"] / "best.pt"), "--data", str(toy["val"]), "--workers", "0",
                         "--out-json", str(tmp_path / "e.json"), "--out-png", str(tmp_path / "e.png"),
                         "--samples", "3", "--no-progress"])
    assert evaluate_run(args) == 0
    text = capsys.readouterr().out
    for label in ("absolute relative difference", "sqr relative difference", "RMSE (linear)", "RMSE (log)", "Baseline"):
        assert label in text
    res = json.loads((tmp_path / "e.json").read_text())
    model_col = [k for k in res["columns"] if k != "Baseline"][0]
    assert res["columns"][model_col]["rmse"] < res["columns"]["Baseline"]["rmse"]
    assert res["pixels"] == res["columns"][model_col]["pixels"] > 0
    grid = cv2.imread(str(tmp_path / "e.png"))
    assert grid.shape[0] > 3 * 96 * 2 and grid.shape[1] >= 4 * 128 * 2


# -- prediction --------------------------------------------------------------------------------------------
class _StubModel(torch.nn.Module):
    """Predicts ``0.01 * (k + 1)`` for the k-th crop of a batch: which object a pixel came from is then visible."""

    inputs = "ds"

    def __init__(self):
        super().__init__()
        self.p = torch.nn.Parameter(torch.zeros(1))

    def forward(self, x):
        k = torch.arange(1, len(x) + 1, dtype=x.dtype).view(-1, 1, 1, 1)
        return 0.01 * k * torch.ones_like(x[:, :1]) + 0 * self.p


def test_predict_frame_masks_and_overlaps():
    H, W = 120, 160
    depth = np.full((H, W), 2.0, np.float32)
    m1 = np.zeros((H, W), bool)
    m1[20:70, 30:100] = True
    m2 = np.zeros((H, W), bool)
    m2[50:100, 80:140] = True                       # overlaps m1 in [50:70, 80:100]
    depth[m1] = 1.5
    depth[m2] = 1.0                                 # object 2 is nearer
    depth[5, 5] = 0                                 # a hole, inpainted
    out = predict_frame(_StubModel(), None, depth, {1: m1, 2: m2}, min_pixels=1)
    assert out.thickness.shape == (H, W) and out.thickness.dtype == np.float32
    np.testing.assert_allclose(out.thickness[m1 & ~m2], 0.01, atol=1e-7)
    np.testing.assert_allclose(out.thickness[m2], 0.02, atol=1e-7)       # nearer object wins the overlap
    assert (out.thickness[~(m1 | m2)] == 0).all() and (out.owner[~(m1 | m2)] == 0).all()
    assert (out.owner[m2] == 2).all() and (out.owner[m1 & ~m2] == 1).all()
    x0, y0, x1, y1 = out.boxes[1]
    assert (x1 - x0) / (y1 - y0) == pytest.approx(4 / 3)


def test_predict_cli_writes_frames(trained, tmp_path):
    import argparse

    from xsection_toolkit.trainer.cli import predict_add_arguments, predict_run
    from xsection_toolkit.trainer.toydata import ellipsoid_crop

    crop = ellipsoid_crop(np.random.default_rng(5), 160, 120)
    inst = crop["mask"].astype(np.int32) * 7
    frames = tmp_path / "frames"
    frames.mkdir()
    np.savez(frames / "000001.npz", rgb=crop["rgb"], depth=crop["depth"], instance=inst, K=crop["K"])
    p = argparse.ArgumentParser()
    predict_add_arguments(p)
    assert predict_run(p.parse_args(["--checkpoint", str(trained["out"] / "best.pt"), "--frames", str(frames),
                                     "--out", str(tmp_path / "pred"), "--no-progress"])) == 0
    with np.load(tmp_path / "pred" / "000001.npz") as z:
        t, owner = z["thickness"], z["instance"]
        assert t.shape == (120, 160) and t.dtype == np.float32 and list(z["ids"]) == [7]
        np.testing.assert_array_equal(z["K"], crop["K"])
    assert (t[inst == 0] == 0).all() and (owner == inst).all() and t[inst == 7].mean() > 0


def test_predict_cli_writes_a_png_beside_the_arrays(trained, tmp_path):
    import argparse

    from xsection_toolkit.trainer.cli import predict_add_arguments, predict_run
    from xsection_toolkit.trainer.toydata import ellipsoid_crop

    crop = ellipsoid_crop(np.random.default_rng(5), 160, 120)
    frames = tmp_path / "frames"
    frames.mkdir()
    np.savez(frames / "000002.npz", rgb=crop["rgb"], depth=crop["depth"], instance=crop["mask"].astype(np.int32) * 3)
    p = argparse.ArgumentParser()
    predict_add_arguments(p)
    assert predict_run(p.parse_args(["--checkpoint", str(trained["out"] / "best.pt"), "--frames", str(frames),
                                     "--out", str(tmp_path / "pred"), "--no-progress"])) == 0
    png = cv2.imread(str(tmp_path / "pred" / "000002.png"))[..., ::-1]
    assert png.shape[0] == 120 and png.shape[1] > 2 * 160  # RGB | thickness | colour bar
    np.testing.assert_array_equal(png[:, :160], crop["rgb"])
    thickness_tile = png[20:, 162:322]  # below the label; off the object the map is black
    assert (thickness_tile[crop["mask"][20:] == 0] == 0).all() and thickness_tile[crop["mask"][20:] > 0].any()


def test_epoch_metrics_print_without_progress_bars(toy, tmp_path, capsys):
    train(_cfg(toy, tmp_path / "quiet", max_steps=4))  # progress=False; 4 steps = one epoch
    out = capsys.readouterr().out
    assert "epoch 1 step 4: train " in out and " rmse " in out, out


# -- amodal silhouette input (--mask-input amodal) ---------------------------------------------------------------
@pytest.fixture(scope="module")
def cluttered(tmp_path_factory):
    """Crops of an ellipsoid partly hidden by a second one in front: mask (visible) and amodal_mask differ."""
    root = tmp_path_factory.mktemp("cluttered")
    return {"train": write_toy_dataset(root / "train", 1, 8, split="train", occluder=True, seed=5),
            "val": write_toy_dataset(root / "val", 1, 4, split="val", occluder=True, seed=6)}


def test_amodal_mask_input_feeds_the_amodal_silhouette_and_keeps_the_visible_loss_mask(cluttered):
    vis = ShardDataset(cluttered["train"], "train")
    amo = ShardDataset(cluttered["train"], "train", mask_input="amodal")
    raw = amo.read_raw(range(len(amo)))
    assert (raw["amodal_mask"] != raw["mask"]).any()  # the toy is really occluded
    x, t, m = amo[list(range(len(amo)))]
    xv, tv, mv = vis[list(range(len(vis)))]
    np.testing.assert_array_equal(x[:, 1].numpy(), raw["amodal_mask"])
    np.testing.assert_array_equal(xv[:, 1].numpy(), raw["mask"])
    torch.testing.assert_close(m, mv)  # the loss keeps the visible silhouette, where thickness is defined
    torch.testing.assert_close(t, tv)
    # The depth channel is centred on the silhouette the network sees.
    want = centre_depth(raw["depth"], raw["amodal_mask"]) * DEPTH_SCALE
    np.testing.assert_allclose(x[:, 0].numpy(), want, atol=1e-5)


def test_amodal_mask_input_augments_the_amodal_silhouette(cluttered):
    from xsection_toolkit.trainer.augment import AugmentConfig

    cfg = AugmentConfig(box=0.0, flip=1.0, silhouette=0.0, colour=0.0, depth_noise_at_1m=0.0, holes=0.0)
    amo = ShardDataset(cluttered["train"], "train", mask_input="amodal", augment=cfg)
    raw = amo.read_raw([2])
    x, _, m = amo[2]
    np.testing.assert_array_equal(x[1].numpy(), raw["amodal_mask"][0][:, ::-1])  # flipped with the crop
    np.testing.assert_array_equal(m[0].numpy(), raw["mask"][0][:, ::-1])


def test_amodal_mask_input_needs_amodal_shards_and_a_silhouette_channel(toy, cluttered):
    shard = sorted((toy["train"] / "shards").glob("*.h5"))[0]
    with pytest.raises(Exception, match=rf"{shard}: no field 'amodal_mask'"):
        ShardDataset(toy["train"], "train", mask_input="amodal")
    with pytest.raises(ValueError, match="needs inputs 'ds'"):
        ShardDataset(cluttered["train"], "train", "rgbd", mask_input="amodal")
    with pytest.raises(ValueError, match="mask_input must be one of"):
        ShardDataset(cluttered["train"], "train", mask_input="both")


def test_training_with_amodal_mask_input_is_recorded_and_evaluated_alike(toy, cluttered, tmp_path):
    import argparse

    from xsection_toolkit.trainer.cli import train_add_arguments, train_config_from_args
    from xsection_toolkit.trainer.evaluate import evaluate_checkpoint

    p = argparse.ArgumentParser()
    train_add_arguments(p)
    args = p.parse_args(["--data", str(cluttered["train"]), "--val-data", str(cluttered["val"]), "--out",
                         str(tmp_path / "amodal"), "--mask-input", "amodal", "--backbone", "resnet18",
                         "--pretrained", "none", "--max-steps", "2", "--batch-size", "4", "--workers", "0",
                         "--no-progress"])
    config = train_config_from_args(args)
    config.pretrained = None
    assert config.mask_input == "amodal"
    train(config)
    ck = ckpt_io.load(tmp_path / "amodal" / "best.pt")
    assert ck["config"]["mask_input"] == "amodal"
    res = evaluate_checkpoint(tmp_path / "amodal" / "best.pt", [cluttered["val"]], num_workers=0, progress=False)
    assert res["pixels"] > 0
    # The checkpoint's silhouette goes with it: evaluating on shards without amodal masks is an error.
    with pytest.raises(Exception, match="no field 'amodal_mask'"):
        evaluate_checkpoint(tmp_path / "amodal" / "best.pt", [toy["val"]], num_workers=0, progress=False)
    with pytest.raises(ValueError, match="mask_input='amodal'"):
        train(_cfg(toy, tmp_path / "ft", backbone=None, inputs=None, mask_input="visible",
                   init_from=str(tmp_path / "amodal" / "best.pt"), max_steps=1))


def test_predict_feeds_an_amodal_model_its_amodal_silhouette_and_pastes_on_the_visible_one(tmp_path):
    """A model trained with --mask-input amodal, given visible masks only, would see another input: an error."""
    seen = []

    class Recorder(_StubModel):
        mask_input = "amodal"

        def forward(self, x):
            seen.append(x[:, 1].detach().numpy().copy())
            return super().forward(x)

    H, W = 120, 160
    depth = np.full((H, W), 1.0, np.float32)
    whole = np.zeros((H, W), bool)
    whole[40:80, 20:140] = True
    visible = whole.copy()
    visible[:, 80:] = False  # its right half hidden by an occluder
    with pytest.raises(ValueError, match="trained on amodal silhouettes"):
        predict_frame(Recorder(), None, depth, {1: visible}, min_pixels=1)
    out = predict_frame(Recorder(), None, depth, {1: visible}, min_pixels=1, amodal_masks={1: whole})
    x0, y0, x1, y1 = out.boxes[1]
    assert x1 - x0 == pytest.approx(120)  # the crop box is the whole silhouette's (the visible one's: 60), as in training
    mask_channel = seen[-1][0]
    assert mask_channel[:, mask_channel.shape[1] * 3 // 4].max() > 0  # the hidden half is in the input
    assert (out.thickness[visible] > 0).all() and (out.thickness[~visible] == 0).all()  # pasted on the visible mask
    from xsection_toolkit.trainer.predict import amodal_masks_from_frame

    frame = {"amodal": np.stack([whole, visible]).astype(np.uint8)}
    masks = amodal_masks_from_frame(frame)
    assert sorted(masks) == [1, 2] and np.array_equal(masks[1], whole)
    assert amodal_masks_from_frame({}) is None


# -- scale-free inputs ("ds+scale") ------------------------------------------------------------------------
def test_pixel_size_by_hand():
    depth = np.zeros((2, 96, 128), np.float32)
    depth[:, :10] = 3.0                      # background
    depth[0, 40:50, 60:70] = 1.2             # object at 1.2 m
    depth[1, 40:50, 60:70] = 0.0             # an object without depth: the crop's valid pixels decide
    mask = np.zeros((2, 96, 128), np.uint8)
    mask[:, 40:50, 60:70] = 1
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    boxes = np.array([[100.0, 50, 356, 242], [0, 0, 128, 96]])   # 256 px wide -> crop focal 250; 128 -> 500
    px = pixel_size_m(depth, mask, boxes, K, (128, 96))
    np.testing.assert_allclose(px, [1.2 / 250, 3.0 / 500], rtol=1e-6)
    with pytest.raises(ValueError, match="crop 0 has no valid depth"):
        pixel_size_m(np.zeros((1, 96, 128), np.float32), mask[:1], boxes[:1], K, (128, 96))
    with pytest.raises(ValueError, match="needs pixel_size"):
        preprocess(depth[0], mask[0], inputs="ds+scale")
    for bad in (0.0, -0.004, np.nan):
        with pytest.raises(ValueError, match="pixel_size must be finite and > 0"):
            preprocess(depth[0], mask[0], inputs="ds+scale", pixel_size=bad)


def test_scale_free_input_is_the_same_for_a_twice_as_large_twice_as_far_object_and_the_output_doubles():
    from xsection_toolkit.trainer.toydata import ellipsoid_crop

    c = ellipsoid_crop(np.random.default_rng(4))
    d1, m = c["depth"][None], c["mask"][None]
    d2 = 2 * d1                                   # the whole scene scaled by 2 about the camera: the same image
    box = np.array([[0.0, 0, 128, 96]])
    p1, p2 = (pixel_size_m(d, m, box, c["K"], (128, 96)) for d in (d1, d2))
    np.testing.assert_allclose(p2, 2 * p1, rtol=1e-6)
    x1, x2 = (preprocess(d, m, inputs="ds+scale", pixel_size=p) for d, p in ((d1, p1), (d2, p2)))
    np.testing.assert_allclose(x2[:, :2], x1[:, :2], atol=1e-5)           # relief in crop pixels, silhouette
    np.testing.assert_allclose(x2[:, 2], 2 * x1[:, 2], rtol=1e-6)          # the pixel size channel (mm)
    np.testing.assert_allclose(x1[:, 2], p1[0] * 1000, rtol=1e-6)
    want = np.clip(centre_depth(d1, m)[0] / (p1[0] * SCALE_UNIT_PX), -SCALE_DEPTH_CLIP, SCALE_DEPTH_CLIP)
    np.testing.assert_allclose(x1[0, 0], want, rtol=1e-5, atol=1e-6)
    far = d1.copy()
    far[0, :8] = 9.0                                                      # a far wall behind a depth edge
    x_far = preprocess(far, m, inputs="ds+scale", pixel_size=p1)
    assert x_far[0, 0].max() == SCALE_DEPTH_CLIP and np.abs(x_far[0, 0][m[0] > 0]).max() < SCALE_DEPTH_CLIP
    metric1, metric2 = preprocess(d1, m), preprocess(d2, m)
    assert np.abs(metric2[:, 0] - metric1[:, 0]).max() > 0.1            # the metric layout sees a different input
    torch.manual_seed(0)
    net = XSectionNet("resnet18", "ds+scale", pretrained=None, decoder="unet", uncertainty="laplace").eval()
    with torch.no_grad():
        (t1, s1), (t2, s2) = (net.predict(torch.from_numpy(x)) for x in (x1, x2))
    assert t1.abs().max() > 0
    torch.testing.assert_close(t2, 2 * t1, rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(s2, 2 * s1, rtol=1e-4, atol=1e-7)
    assert net.blend.in_channels == 2                                     # the size channel bypasses the network


def test_scale_free_dataset_uses_each_crops_box_after_augmentation(toy):
    from xsection_toolkit.trainer.augment import AugmentConfig

    plain = ShardDataset(toy["train"], "train", "ds+scale")
    raw = plain.read_raw([0, 1, 2])
    x, t, m = plain.get_batch([0, 1, 2])
    assert x.shape[1] == 3
    for k in range(3):
        sel = (raw["mask"][k] > 0) & (raw["depth"][k] > 0)
        want = raw["depth"][k][sel].mean() / raw["K"][k][0, 0]             # toy crops: box = the frame
        np.testing.assert_allclose(x[k, 2].numpy(), want * 1000, rtol=1e-5)
    zoom_out = AugmentConfig(flip=0.0, box=1.0, box_shift=0.0, box_scale=(1.25, 1.25), depth_noise_at_1m=0.0,
                             holes=0.0, silhouette=0.0, colour=0.0)
    aug = ShardDataset(toy["train"], "train", "ds+scale", augment=zoom_out)
    xa, _, _ = aug.get_batch([0, 1, 2])
    # A 1.25x box drawn into the same 128x96 crop: each crop pixel covers 1.25x as much (up to the mean depth
    # of the resampled silhouette, whose edge pixels are deeper: measured 1.274-1.279); without the box, 1.0.
    np.testing.assert_allclose(xa[:, 2, 0, 0].numpy() / x[:, 2, 0, 0].numpy(), 1.25, rtol=0.04)


def test_training_and_prediction_with_scale_free_inputs(toy, tmp_path):
    from xsection_toolkit.trainer.toydata import ellipsoid_crop

    seed_everything(0)
    fresh = XSectionNet("resnet18", "ds+scale", pretrained=None, decoder="unet")
    v0 = validate(fresh, make_loader(ShardDataset(toy["val"], "val", "ds+scale"), batch_size=16, num_workers=0),
                  torch.device("cpu"))["loss"]
    s = train(_cfg(toy, tmp_path / "run", inputs="ds+scale", decoder="unet", max_steps=40))
    assert s["best_val_loss"] < v0 / 3, (v0, s["best_val_loss"])
    model, ck = ckpt_io.load_model(tmp_path / "run" / "best.pt")
    assert model.inputs == "ds+scale" and ck["scale_unit_px"] == SCALE_UNIT_PX
    other_unit = {k: v for k, v in ck.items() if k != "format"}
    other_unit["scale_unit_px"] = 2 * SCALE_UNIT_PX       # trained in other units: its metres would be off 2x
    ckpt_io.save(tmp_path / "other-unit.pt", other_unit)
    with pytest.raises(ValueError, match=r"other-unit\.pt: field 'scale_unit_px' is 20"):
        ckpt_io.load_model(tmp_path / "other-unit.pt")
    c = ellipsoid_crop(np.random.default_rng(9))
    frame_depth = np.zeros((240, 320), np.float32)
    frame_depth[72:168, 96:224] = c["depth"]
    mask = np.zeros((240, 320), bool)
    mask[72:168, 96:224] = c["mask"] > 0
    with pytest.raises(ValueError, match="intrinsics K"):
        predict_frame(model, None, frame_depth, {1: mask})
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    pred = predict_frame(model, None, frame_depth, {1: mask}, K=K)
    assert np.isfinite(pred.thickness).all() and (pred.thickness[mask] > 0).mean() > 0.9
    assert not pred.thickness[~mask].any()
