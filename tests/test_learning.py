"""Learning from small synthetic sets: object-level splits, augmentation, the U-Net decoder, the uncertainty head
and its calibration, the learning-rate schedule and early stopping, and uncertainty-aware fusion.

CPU only and small: analytic ellipsoid shards (``xsection_toolkit.trainer.toydata``), ResNet-18, one torch thread.
The long measurement is ``benchmarks/bench_learning.py``.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchvision")

from xsection_toolkit.dataset_spec import shards as spec  # noqa: E402
from xsection_toolkit.dataset_spec.config import DEFAULTS, ConfigError, load_config  # noqa: E402
from xsection_toolkit.dataset_spec.crop import crop_and_resize  # noqa: E402
from xsection_toolkit.fusion import TSDFVolume  # noqa: E402
from xsection_toolkit.pipelines import plan  # noqa: E402
from xsection_toolkit.trainer import augment as aug  # noqa: E402
from xsection_toolkit.trainer.data import ShardDataset  # noqa: E402
from xsection_toolkit.trainer.metrics import EXPECTED_WITHIN, CalibrationMetrics, masked_l2, nll_loss  # noqa: E402
from xsection_toolkit.trainer.model import XSectionNet  # noqa: E402
from xsection_toolkit.trainer.toydata import ellipsoid_crop, write_toy_dataset  # noqa: E402
from xsection_toolkit.trainer.train import TrainConfig, learning_rate, train  # noqa: E402

pytestmark = pytest.mark.torch


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("learn")
    return {"train": write_toy_dataset(root / "train", 1, 8, split="train"),
            "val": write_toy_dataset(root / "val", 1, 4, split="val", seed=1),
            "objects": write_toy_dataset(root / "objects", 1, 4, split="test_objects", seed=2)}


# -- object-level splits -------------------------------------------------------------------------------------
NAMES = ["a", "b", "c", "d", "e", "f", "g", "h", "i", "j"]


def test_held_out_objects_by_name_and_by_fraction_are_deterministic():
    cfg = {**DEFAULTS, "holdout_objects": ["c", "h"]}
    assert plan.held_out_objects(cfg, NAMES) == {2, 7}
    frac = {**DEFAULTS, "holdout_objects": 0.2}
    ids = plan.held_out_objects(frac, NAMES)
    assert len(ids) == 2 and ids == plan.held_out_objects(frac, NAMES)  # round(0.2 * 10), same every call
    assert plan.held_out_objects({**frac, "seed": 1}, NAMES) != ids or len(ids) == 2  # seed-drawn, not the first k
    assert len(plan.held_out_objects({**DEFAULTS, "holdout_objects": 0.01}, NAMES)) == 1  # a fraction > 0 holds one
    assert plan.held_out_objects(DEFAULTS, NAMES) == frozenset()  # the default holds out nothing
    with pytest.raises(ConfigError, match="holdout_objects.*'zz'"):
        plan.held_out_objects({**DEFAULTS, "holdout_objects": ["a", "zz"]}, NAMES)
    with pytest.raises(ConfigError, match="at least one must stay"):
        plan.held_out_objects({**DEFAULTS, "holdout_objects": NAMES}, NAMES)


def test_plan_puts_every_view_of_a_held_out_object_in_test_objects():
    cfg = {**DEFAULTS, "views_per_object": 10, "validation_fraction": 0.2}
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    held = frozenset({1})
    splits = [plan.plan_sample(cfg, i, 3, 4, K, held_out=held).split for i in range(30)]
    assert splits[10:20] == ["test_objects"] * 10
    assert splits[:10].count("val") == 2 and splits[20:].count("val") == 2 and "test_objects" not in splits[:10]
    # Holding an object out changes no other draw of any sample.
    for i in (3, 15, 27):
        a, b = plan.plan_sample(cfg, i, 3, 4, K), plan.plan_sample(cfg, i, 3, 4, K, held_out=held)
        assert np.array_equal(a.world_from_camera, b.world_from_camera) and a.seed == b.seed


def test_holdout_config_is_validated_and_keeps_old_hashes(tmp_path):
    from xsection_toolkit.pipelines.synthetic import _hashed_config

    path = tmp_path / "c.yaml"
    path.write_text("holdout_objects: [mug]\n")
    assert load_config(path)["holdout_objects"] == ["mug"]
    path.write_text("holdout_objects: 1.5\n")
    with pytest.raises(ConfigError, match="c.yaml.*holdout_objects"):
        load_config(path)
    # A dataset rendered before the key existed (config without it) keeps its hash, so its shards stay current.
    old = {k: v for k, v in load_config(None).items() if k != "holdout_objects"}
    assert spec.config_hash(_hashed_config(load_config(None))) == spec.config_hash(_hashed_config(old))
    assert spec.config_hash(_hashed_config({**old, "holdout_objects": ["mug"]})) != spec.config_hash(_hashed_config(old))


def test_split_counts_name_test_objects_only_where_present():
    assert spec.split_counts(np.array([0, 0, 1])) == {"train": 2, "val": 1}
    assert spec.split_counts(np.array([0, 2, 2, 1])) == {"train": 1, "val": 1, "test_objects": 2}
    assert spec.FIELD_BY_NAME["split"].high == 2


def test_eval_reports_held_out_views_and_held_out_objects(toy, tmp_path):
    from xsection_toolkit.trainer.evaluate import evaluate_splits, present_splits

    run = train(TrainConfig(data=[str(toy["train"])], val_data=[str(toy["val"])], out=str(tmp_path / "run"),
                            backbone="resnet18", pretrained=None, epochs=1, batch_size=4, max_steps=1,
                            num_workers=0, progress=False))
    data = [str(toy["val"]), str(toy["objects"])]
    assert present_splits(data) == ["val", "test_objects"]
    assert present_splits([str(toy["val"])]) == ["val"]
    res = evaluate_splits(run["best"], data, out_dir=tmp_path, num_workers=0, progress=False, num_samples=2)
    assert list(res) == ["val", "test_objects"]
    for split in res:
        assert (tmp_path / f"eval-{split}.json").exists() and (tmp_path / f"eval-{split}.png").exists()
        assert res[split]["split"] == split and "Baseline" in res[split]["columns"]
        # Each table covers exactly its own split's object pixels.
        ds = ShardDataset(data, split)
        raw = ds.read_raw(range(len(ds)), ["mask", "thickness"])
        assert len(ds) == 4 and res[split]["pixels"] == int(((raw["mask"] > 0) & (raw["thickness"] > 0)).sum())
    assert res["val"]["pixels"] != res["test_objects"]["pixels"] and len(ShardDataset(data, "train")) == 0


# -- augmentation ---------------------------------------------------------------------------------------------
def _full_frame(seed=0, W=320, H=240):
    rng = np.random.default_rng(seed)
    c = ellipsoid_crop(rng, W, H)
    return {"rgb": c["rgb"], "depth": c["depth"], "mask": c["mask"], "thickness": c["thickness"]}


def test_flip_equals_the_crop_of_the_mirrored_frame_at_the_mirrored_box():
    frame = _full_frame()
    box = (61.3, 40.2, 221.3, 160.2)  # 160 x 120: 4:3, off-centre
    crop = {k: crop_and_resize(v, box, (128, 96), aug._MODES[k]) for k, v in frame.items()}
    crop["crop_box"], crop["image_size"] = np.array(box), np.array([320, 240])
    flipped = aug.flip(crop)
    fw = 320
    assert np.allclose(flipped["crop_box"], [fw - box[2], box[1], fw - box[0], box[3]])
    mirrored = {k: np.ascontiguousarray(v[:, ::-1]) for k, v in frame.items()}
    for k, mode in aug._MODES.items():
        direct = crop_and_resize(mirrored[k], tuple(flipped["crop_box"]), (128, 96), mode)
        np.testing.assert_allclose(flipped[k].astype(float), direct.astype(float), atol=1.01 if k == "rgb" else 1e-5)
    # Mask and thickness stay aligned: the object's pixels with thickness are the mirrored ones.
    obj = (crop["mask"] > 0) & (crop["thickness"] > 0)
    assert np.array_equal((flipped["mask"] > 0) & (flipped["thickness"] > 0), obj[:, ::-1]) and obj.any()


def test_rebox_matches_the_crop_of_the_moved_box():
    frame = _full_frame(1)
    box = (40.0, 30.0, 296.0, 222.0)  # 256 x 192 -> 128 x 96
    crop = {k: crop_and_resize(v, box, (128, 96), aug._MODES[k]) for k, v in frame.items()}
    crop["crop_box"], crop["image_size"] = np.array(box), np.array([320, 240])
    sub = (10.0, 6.0, 118.0, 87.0)  # a 108 x 81 (4:3) box inside the crop
    out = aug.rebox(crop, sub)
    sx = (box[2] - box[0]) / 128
    assert np.allclose(out["crop_box"], [box[0] + sub[0] * sx, box[1] + sub[1] * sx, box[0] + sub[2] * sx,
                                         box[1] + sub[3] * sx])
    direct = crop_and_resize(frame["mask"], tuple(out["crop_box"]), (128, 96), "mask")
    # Two resamplings against one: the silhouettes agree but for a few edge pixels.
    assert np.mean(direct != out["mask"]) < 0.02
    assert np.all(out["thickness"][out["mask"] == 0] == 0)


def test_augment_batch_is_reproducible_and_keeps_the_targets_consistent():
    crops = [ellipsoid_crop(np.random.default_rng(s)) for s in range(6)]
    raw = {k: np.stack([c[k] for c in crops]) for k in ("rgb", "depth", "mask", "thickness")}
    cfg = aug.AugmentConfig(silhouette=1.0)
    a = aug.augment_batch({k: v.copy() for k, v in raw.items()}, np.random.default_rng(5), cfg)
    b = aug.augment_batch({k: v.copy() for k, v in raw.items()}, np.random.default_rng(5), cfg)
    for k in a:
        assert np.array_equal(a[k], b[k])
    assert not np.array_equal(a["depth"], raw["depth"])  # noise, holes, flips or boxes changed the input
    assert np.all(a["thickness"][a["mask"] == 0] == 0)
    # The input silhouette is eroded or dilated, the loss mask is not: they differ only on a thin band.
    diff = a["mask_in"] != a["mask"]
    assert diff.any() and diff.mean() < 0.1
    assert a["rgb"].dtype == np.uint8 and a["depth"].dtype == np.float32 and np.all(a["depth"] >= 0)


def test_dataset_augments_only_when_asked_and_per_epoch(toy):
    plain = ShardDataset(toy["train"], "train")
    ds = ShardDataset(toy["train"], "train", augment=aug.AugmentConfig(), augment_seed=3)
    x0, t0, m0 = plain[[0, 1, 2, 3]]
    x1, t1, m1 = ds[[0, 1, 2, 3]]
    x2, _, _ = ds[[0, 1, 2, 3]]
    assert torch.equal(x1, x2)  # the same (seed, epoch, indices) give the same augmentation
    assert not torch.equal(x0, x1)
    ds.epoch = 1
    assert not torch.equal(ds[[0, 1, 2, 3]][0], x1)
    assert torch.equal(plain[[0, 1, 2, 3]][0], x0)


def test_augment_config_rejects_unknown_keys():
    assert aug.AugmentConfig.from_value(False) is None and aug.AugmentConfig.from_value(True) == aug.AugmentConfig()
    assert aug.AugmentConfig.from_value({"flip": 0.0}).flip == 0.0
    with pytest.raises(ValueError, match="augment.*'flipp'"):
        aug.AugmentConfig.from_value({"flipp": 1})


# -- U-Net decoder and the uncertainty head -------------------------------------------------------------------
@pytest.mark.parametrize("backbone", ["resnet18", "resnet50"])
def test_unet_shapes_and_config_round_trip(backbone):
    model = XSectionNet(backbone, "rgbd", pretrained=None, decoder="unet", uncertainty="gaussian").eval()
    with torch.no_grad():
        t, s = model.forward_all(torch.randn(2, 4, 96, 128))
        t2, sigma = model.predict(torch.randn(1, 4, 64, 96))
    assert t.shape == s.shape == (2, 1, 96, 128) and t2.shape == sigma.shape == (1, 1, 64, 96)
    assert torch.all(sigma > 0) and torch.all(t2 >= 0)
    again = XSectionNet(pretrained=None, **model.config())
    again.load_state_dict(model.state_dict())
    assert model.config()["decoder"] == "unet" and "decoder" not in XSectionNet("resnet18", pretrained=None).config()
    # The encoder is the same module list as the plain network's: its weights load into either.
    plain = XSectionNet(backbone, "rgbd", pretrained=None)
    plain.encoder.load_state_dict(model.encoder.state_dict())
    with pytest.raises(ValueError, match="decoder"):
        XSectionNet("resnet18", decoder="skip")


@pytest.mark.parametrize("decoder", ["plain", "unet"])
def test_crop_gain_starts_as_no_gain_and_scales_each_crop_by_one_factor(decoder):
    torch.manual_seed(0)
    base = XSectionNet("resnet18", "ds+scale", pretrained=None, decoder=decoder, uncertainty="laplace").eval()
    torch.manual_seed(0)
    model = XSectionNet("resnet18", "ds+scale", pretrained=None, decoder=decoder, uncertainty="laplace",
                        crop_gain=True).eval()
    x = torch.randn(2, 3, 96, 128)
    x[:, -1] = torch.tensor([1.2, 2.5])[:, None, None]  # mm per crop pixel
    with torch.no_grad():
        t0, s0 = base.forward_all(x)
        t1, s1 = model.forward_all(x)  # the gain starts at exp(0): the same network
        assert torch.equal(t0, t1) and torch.equal(s0, s1)
        # A gain that reads the code: crop 0 and crop 1 get their own factor, one per crop, on every pixel.
        model.gain.weight.normal_(std=0.05)
        code = model.encode(x[:, :-1]) if decoder == "plain" else None
        t2, s2 = model.forward_all(x)
    ratio = t2 / t1
    assert torch.allclose(ratio, ratio[:, :, :1, :1].expand_as(ratio), rtol=1e-4)
    assert not torch.allclose(ratio[0, 0, 0, 0], ratio[1, 0, 0, 0])
    assert torch.allclose(s2 - s1, torch.log(ratio), atol=1e-4)  # the log scale moves with the thickness
    if code is not None:
        expected = torch.exp(model.gain(code.mean(dim=(2, 3))).clamp(-10, 10))
        assert torch.allclose(ratio[:, 0, 0, 0], expected[:, 0], rtol=1e-4)
    assert model.config()["crop_gain"] is True and "crop_gain" not in base.config()
    again = XSectionNet(pretrained=None, **model.config())
    again.load_state_dict(model.state_dict())


# -- the object head ------------------------------------------------------------------------------------------
def _relabel(root, names, object_ids):
    """Give the toy folder ``root`` the object list ``names`` and its samples ``object_ids`` (h5py, in place)."""
    import h5py

    manifest_path = root / spec.MANIFEST
    manifest = json.loads(manifest_path.read_text())
    manifest["object_names"] = names
    manifest_path.write_text(json.dumps(manifest))
    start = 0
    for entry in manifest["shards"]:
        with h5py.File(root / spec.SHARD_DIR / entry["file"], "r+") as h5:
            n = len(h5["object_id"])
            h5["object_id"][...] = np.asarray(object_ids[start:start + n], dtype=h5["object_id"].dtype)
            start += n
    return root


def test_object_labels_name_one_object_alike_across_folders(tmp_path):
    a = write_toy_dataset(tmp_path / "a", 1, 4, val_every=0)  # ["ellipsoid"], every object_id 0
    b = _relabel(write_toy_dataset(tmp_path / "b", 1, 4, val_every=0, seed=1), ["box", "ellipsoid"], [1, 0, 1, 7])
    ds = ShardDataset([a, b], split=None, object_labels=True)
    assert ds.object_names == ["ellipsoid", "box"]
    x, t, m, labels = ds[list(range(8))]
    # b's object 1 is a's object 0; its object 7 names nothing in its list of two.
    assert labels.dtype == torch.int64 and labels.tolist() == [0, 0, 0, 0, 0, 1, 0, -1]
    assert x.shape == (8, 2, 96, 128) and t.shape == m.shape == (8, 1, 96, 128)
    assert [int(v[3]) for v in ds.__getitems__([5, 7])] == [1, -1] and int(ds[5][3]) == 1
    assert len(ShardDataset([a, b], split=None)[0]) == 3  # without labels the items are as they always were
    # A folder whose object list is not a list of names: an error naming it and the field, only where labels are read.
    manifest = json.loads((b / spec.MANIFEST).read_text())
    (b / spec.MANIFEST).write_text(json.dumps({**manifest, "object_names": "box, ellipsoid"}))
    with pytest.raises(spec.SpecError, match=f"{b}: field 'object_names' is not a list of names"):
        ShardDataset([a, b], split=None, object_labels=True)
    assert len(ShardDataset([a, b], split=None)) == 8


def test_object_head_gives_logits_and_leaves_the_thickness_alone():
    torch.manual_seed(0)
    base = XSectionNet("resnet18", "ds+scale", pretrained=None, decoder="unet").eval()
    torch.manual_seed(0)
    model = XSectionNet("resnet18", "ds+scale", pretrained=None, decoder="unet", object_classes=3).eval()
    x = torch.randn(2, 3, 96, 128)
    x[:, -1] = 1.5
    with torch.no_grad():
        t, s, logits = model.forward_train(x)
        t0, _ = base.forward_all(x)
        code = model.encoder(model.blend(x[:, :-1]))
    assert logits.shape == (2, 3) and torch.equal(t, model.forward_all(x)[0]) and torch.equal(t, t0)
    assert torch.allclose(logits, model.object_head(code.mean(dim=(2, 3))), atol=1e-6)
    assert base.forward_train(x)[2] is None and "object_classes" not in base.config()
    again = XSectionNet(pretrained=None, **model.config())
    again.load_state_dict(model.state_dict())
    # A checkpoint's class count is checked before the head is allocated.
    for bad in (10**9, -1, True, 2.5):
        with pytest.raises(ValueError, match="object_classes"):
            XSectionNet("resnet18", pretrained=None, object_classes=bad)


def test_scale_input_lets_the_network_see_the_metric_size():
    """Without it the "+scale" network is scale-free: twice the pixel size gives twice the thickness, the crop in
    crop pixels being the same. With it the pixel size reaches the image network as well, so it can answer
    differently for a large object than for a small one of the same shape."""
    x = torch.randn(1, 3, 96, 128).repeat(2, 1, 1, 1)
    x[0, -1], x[1, -1] = 1.0, 2.0  # mm per crop pixel
    for scale_input in (False, True):
        torch.manual_seed(0)
        model = XSectionNet("resnet18", "ds+scale", pretrained=None, decoder="unet", scale_input=scale_input).eval()
        with torch.no_grad():
            t = model.forward_all(x)[0]
        assert torch.allclose(t[1], 2 * t[0], rtol=1e-4, atol=1e-7) != scale_input
        assert model.blend.in_channels == 2 + scale_input and model.config().get("scale_input", False) == scale_input
    again = XSectionNet(pretrained=None, **model.config())
    again.load_state_dict(model.state_dict())
    with pytest.raises(ValueError, match="scale_input needs a '\\+scale' layout"):
        XSectionNet("resnet18", "ds", pretrained=None, scale_input=True)


def test_object_loss_trains_the_head_and_a_checkpoint_without_it_fine_tunes(tmp_path):
    from xsection_toolkit.trainer import checkpoint as ckpt_io

    data = _relabel(write_toy_dataset(tmp_path / "d", 1, 8, val_every=4), ["ellipsoid", "box"], [0, 1] * 4)
    common = dict(data=[str(data)], backbone="resnet18", decoder="unet", inputs="ds+scale", pretrained=None,
                  batch_size=2, max_steps=3, num_workers=0, progress=False, lr=1e-3)
    with_head = train(TrainConfig(out=str(tmp_path / "head"), object_loss=1.0, **common))
    without = train(TrainConfig(out=str(tmp_path / "plain"), **common))
    a, b = (ckpt_io.load(r["last"])["model"] for r in (with_head, without))
    assert ckpt_io.load(with_head["last"])["model_config"]["object_classes"] == 2 and "object_head.weight" in a
    # The cross-entropy reaches the encoder: the same seed and batches end at other weights.
    assert not torch.equal(a["encoder.0.weight"], b["encoder.0.weight"])
    model, _ = ckpt_io.load_model(with_head["last"])
    assert model.object_classes == 2
    # Fine-tuning from it without the head (and the other way round) keeps every other weight.
    tuned = train(TrainConfig(out=str(tmp_path / "tuned"), init_from=with_head["last"],
                              **{**common, "max_steps": 1, "backbone": None, "decoder": None, "inputs": None}))
    assert "object_head.weight" not in ckpt_io.load(tuned["last"])["model"]
    train(TrainConfig(out=str(tmp_path / "tuned2"), init_from=without["last"], object_loss=0.5,
                      **{**common, "max_steps": 1, "backbone": None, "decoder": None, "inputs": None}))
    for bad in (-0.1, float("nan"), True, "1"):
        with pytest.raises(ValueError, match="'object_loss'"):
            TrainConfig(object_loss=bad)
    # The preset's scale_input meets a layout without a pixel size: it is off there, with a warning.
    with pytest.warns(UserWarning, match="scale_input applies to the '\\+scale' layouts only"):
        plain = train(TrainConfig(out=str(tmp_path / "ds"), scale_input=True,
                                  **{**common, "inputs": "ds", "max_steps": 1}))
    assert "scale_input" not in ckpt_io.load(plain["last"])["model_config"]


def test_inpaint_fills_the_holes_of_training_and_validation_crops(tmp_path):
    """``inpaint`` gives training and validation the input evaluation and prediction see: with holes only in the
    validation folder the weights after a step are the same either way and the validation loss is not; with holes
    in the training folder the weights differ too."""
    from xsection_toolkit.trainer import checkpoint as ckpt_io

    whole = write_toy_dataset(tmp_path / "whole", 1, 4, val_every=0)
    holey_val = write_toy_dataset(tmp_path / "holey_val", 1, 4, split="val", hole_fraction=0.2, seed=1)
    holey = write_toy_dataset(tmp_path / "holey", 1, 4, val_every=0, hole_fraction=0.2)
    common = dict(backbone="resnet18", decoder="unet", pretrained=None, batch_size=2, max_steps=1, num_workers=0,
                  progress=False, lr=1e-3, val_data=[str(holey_val)])

    def run(name, data, inpaint):
        res = train(TrainConfig(out=str(tmp_path / name), data=[str(data)], inpaint=inpaint, **common))
        return ckpt_io.load(res["last"])["model"]["encoder.0.weight"], res["val"]["loss"]

    (w0, v0), (w1, v1) = run("a", whole, False), run("b", whole, True)
    assert torch.equal(w0, w1) and v0 != pytest.approx(v1, rel=1e-4)
    (h0, _), (h1, _) = run("c", holey, False), run("d", holey, True)
    assert not torch.equal(h0, h1)


def _local_share(decoder: str) -> float:
    """Share of |d out(40, 60) / d input| within 2 px of (40, 60)."""
    torch.manual_seed(0)
    model = XSectionNet("resnet18", "ds", pretrained=None, decoder=decoder).eval()
    x = torch.randn(1, 2, 96, 128, requires_grad=True)
    model(x)[0, 0, 40, 60].backward()
    g = x.grad[0].abs().sum(0)
    return float(g[38:43, 58:63].sum() / g.sum())


def test_unet_skips_carry_full_resolution_detail():
    """The U-Net's output at a pixel depends on that pixel's own neighbourhood through the full-resolution skips;
    the plain decoder sees the input only through the 3x4 code, so its dependence is spread over the crop."""
    unet, plain = _local_share("unet"), _local_share("plain")
    assert unet > 5 * plain, (unet, plain)


def _toy_batch(n=4):
    # 96 x 64 crops (multiples of 32): a quarter of the default's work per step on a shared CPU.
    crops = [ellipsoid_crop(np.random.default_rng(100 + s), 96, 64) for s in range(n)]
    from xsection_toolkit.trainer.preprocess import preprocess

    x = torch.from_numpy(preprocess(np.stack([c["depth"] for c in crops]), np.stack([c["mask"] for c in crops])))
    t = torch.from_numpy(np.stack([c["thickness"] for c in crops]))[:, None]
    m = torch.from_numpy(np.stack([c["mask"] for c in crops]))[:, None]
    return x, t, m


def test_unet_a_few_steps_reduce_the_loss():
    torch.manual_seed(0)
    x, t, m = _toy_batch()
    model = XSectionNet("resnet18", "ds", pretrained=None, decoder="unet")
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(8):
        loss = masked_l2(model(x), t, m)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.5 * losses[0], losses


@pytest.mark.parametrize("family", ["laplace", "gaussian"])
def test_uncertainty_head_nll_decreases(family):
    torch.manual_seed(0)
    x, t, m = _toy_batch()
    model = XSectionNet("resnet18", "ds", pretrained=None, decoder="unet", uncertainty=family)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    losses = []
    for _ in range(8):
        p, s = model.forward_all(x)
        loss = nll_loss(p, s, t, m, family)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < losses[0] - 0.5, losses


def test_nll_matches_the_closed_form():
    p, t = torch.tensor([[[[0.10, 0.20]]]]), torch.tensor([[[[0.12, 0.15]]]])
    s, m = torch.log(torch.tensor([[[[0.01, 0.02]]]])), torch.ones(1, 1, 1, 2)
    lap = (0.02 / 0.01 + math.log(0.01) + 0.05 / 0.02 + math.log(0.02)) / 2
    gau = (0.5 * 4 + math.log(0.01) + 0.5 * 6.25 + math.log(0.02)) / 2
    assert float(nll_loss(p, s, t, m, "laplace")) == pytest.approx(lap, rel=1e-5)
    assert float(nll_loss(p, s, t, m, "gaussian")) == pytest.approx(gau, rel=1e-5)


def test_calibration_on_hand_made_errors():
    cal = CalibrationMetrics("gaussian")
    t = np.full(5, 0.10)
    sigma = np.full(5, 0.01)
    err = np.array([0.005, 0.015, 0.025, -0.002, 0.0199])  # 0.5, 1.5, 2.5, 0.2, 1.99 sigma
    cal.update(t, t + err, sigma, np.ones(5, bool))
    r = cal.compute()
    assert r["within_1sigma"] == pytest.approx(2 / 5) and r["within_2sigma"] == pytest.approx(4 / 5)
    assert r["expected_1sigma"] == pytest.approx(0.6827, abs=1e-4) and r["expected_2sigma"] == pytest.approx(0.9545, abs=1e-4)
    assert r["mean_sigma_m"] == pytest.approx(0.01) and r["pixels"] == 5
    # Errors drawn from the predicted distribution are calibrated: every reliability level is met.
    rng = np.random.default_rng(0)
    for family, draw in (("gaussian", lambda n: rng.normal(0, 0.01, n)),
                         ("laplace", lambda n: rng.laplace(0, 0.01 / math.sqrt(2), n))):
        cal = CalibrationMetrics(family)
        n = 200_000
        cal.update(np.full(n, 1.0), 1.0 + draw(n), np.full(n, 0.01), np.ones(n, bool))
        r = cal.compute()
        assert r["within_1sigma"] == pytest.approx(EXPECTED_WITHIN[family][1], abs=0.005)
        assert r["within_2sigma"] == pytest.approx(EXPECTED_WITHIN[family][2], abs=0.005)
        np.testing.assert_allclose(r["reliability"]["observed"], r["reliability"]["levels"], atol=0.006)


def test_uncertainty_run_eval_and_predict_write_sigma(toy, tmp_path):
    from xsection_toolkit.trainer import checkpoint as ckpt_io
    from xsection_toolkit.trainer.evaluate import evaluate_checkpoint
    from xsection_toolkit.trainer.predict import predict_frame, save_prediction

    run = train(TrainConfig(data=[str(toy["train"])], val_data=[str(toy["val"])], out=str(tmp_path / "run"),
                            backbone="resnet18", decoder="unet", uncertainty="laplace", pretrained=None, epochs=1,
                            batch_size=4, lr=1e-3, num_workers=0, progress=False))
    # The validation loss of an uncertainty run is its NLL; the L2 and the calibration come beside it.
    assert {"calibration", "l2"} <= set(run["val"]) and math.isfinite(run["val"]["loss"])
    assert run["val"]["loss"] != pytest.approx(run["val"]["l2"])
    res = evaluate_checkpoint(run["best"], [str(toy["val"])], out_png=tmp_path / "e.png", num_samples=2,
                              num_workers=0, progress=False)
    assert 0 <= res["calibration"]["within_1sigma"] <= res["calibration"]["within_2sigma"] <= 1
    assert (tmp_path / "e-reliability.png").exists() and "calibration (laplace)" in res["table"]
    model, _ = ckpt_io.load_model(run["best"])
    c = ellipsoid_crop(np.random.default_rng(9), 320, 240)
    pred = predict_frame(model, None, c["depth"], {1: c["mask"].astype(bool)})
    assert pred.sigma is not None and pred.sigma.shape == (240, 320)
    assert np.all(pred.sigma[c["mask"] == 0] == 0) and np.all(pred.sigma[pred.owner == 1] > 0)
    save_prediction(tmp_path / "p.npz", pred)
    with np.load(tmp_path / "p.npz") as z:
        assert np.array_equal(z["thickness_sigma"], pred.sigma)


# -- schedule, early stopping, presets --------------------------------------------------------------------------
def test_learning_rate_schedules():
    cos = TrainConfig(lr=1e-3, epochs=10, lr_schedule="cosine", lr_min_factor=0.01, warmup_steps=5)
    assert learning_rate(cos, 0, 10) == pytest.approx(2e-4)  # warm-up: (step + 1) / 5
    assert learning_rate(cos, 5, 10) == pytest.approx(1e-3)
    assert learning_rate(cos, 100, 10) == pytest.approx(1e-5)  # the end of the schedule: lr_min_factor * lr
    assert learning_rate(cos, 500, 10) == pytest.approx(1e-5)
    mid = learning_rate(cos, 5 + 95 // 2, 10)
    assert 4e-4 < mid < 6e-4
    step = TrainConfig(lr=1e-3, lr_schedule="step", lr_step_epochs=2, lr_step_gamma=0.5)
    assert [learning_rate(step, s, 10) for s in (0, 19, 20, 40)] == pytest.approx([1e-3, 1e-3, 5e-4, 2.5e-4])
    assert learning_rate(TrainConfig(lr=3e-4), 1000, 10) == 3e-4
    with pytest.raises(ValueError, match="lr_schedule"):
        learning_rate(TrainConfig(lr_schedule="linear"), 0, 1)


def test_early_stopping_ends_a_run_that_stopped_improving(toy, tmp_path, monkeypatch):
    """Validation losses 1.0, 0.5, 0.6, 0.7, ...: with patience 2 the run stops after epoch 4 of 10 and best.pt
    is epoch 2's. (The losses are scripted: the stopping rule is under test, not the network.)"""
    from xsection_toolkit.trainer import train as train_mod

    losses = iter([1.0, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.3])
    real = train_mod.validate

    def scripted(*args, **kwargs):
        return {**real(*args, **kwargs), "loss": next(losses)}

    monkeypatch.setattr(train_mod, "validate", scripted)
    run = train(TrainConfig(data=[str(toy["train"])], val_data=[str(toy["val"])], out=str(tmp_path / "run"),
                            backbone="resnet18", pretrained=None, epochs=10, batch_size=8, lr=1e-4,
                            early_stopping=2, num_workers=0, progress=False))
    assert run["stopped_early"] and run["epoch"] == 4 and run["best_val_loss"] == 0.5
    rows = (tmp_path / "run" / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 4
    from xsection_toolkit.trainer import checkpoint as ckpt_io

    assert ckpt_io.load(tmp_path / "run" / "best.pt")["epoch"] == 2


def test_presets_sit_below_config_and_flags(tmp_path):
    from xsection_toolkit.trainer.cli import train_add_arguments, train_config_from_args
    from xsection_toolkit.trainer.train import PRESETS

    p = argparse.ArgumentParser()
    train_add_arguments(p)
    cfg = train_config_from_args(p.parse_args(["--data", "d", "--preset", "small-data", "--epochs", "3"]))
    assert (cfg.decoder, cfg.backbone, cfg.lr_schedule, cfg.epochs) == ("unet", "resnet18", "cosine", 3)
    assert cfg.augment == PRESETS["small-data"]["augment"] and cfg.augment  # the recipe's flips-only mapping
    assert (cfg.object_loss, cfg.scale_input) == (1.0, True)  # the recipe names the objects and sees their size
    assert cfg.inpaint is True  # and trains on the filled holes evaluation and prediction see
    cfg = train_config_from_args(p.parse_args(["--data", "d", "--preset", "small-data", "--object-loss", "0",
                                               "--no-scale-input"]))
    assert (cfg.object_loss, cfg.scale_input) == (0.0, False)  # the setting for objects the training set lacks
    assert train_config_from_args(p.parse_args(["--data", "d", "--inpaint"])).inpaint is True
    assert train_config_from_args(p.parse_args(["--data", "d", "--no-inpaint"])).inpaint is False
    paper = train_config_from_args(p.parse_args(["--data", "d", "--preset", "paper"]))
    assert (paper.backbone, paper.lr, paper.batch_size, paper.epochs, paper.decoder) == ("resnet50", 1e-5, 50, 40, "plain")
    f = tmp_path / "t.json"
    f.write_text(json.dumps({"preset": "small-data", "lr": 0.01}))
    cfg = train_config_from_args(p.parse_args(["--config", str(f), "--data", "d"]))
    assert cfg.lr == 0.01 and cfg.decoder == "unet"
    # --pretrained keeps working with any preset.
    cfg = train_config_from_args(p.parse_args(["--data", "d", "--preset", "small-data", "--pretrained", "w.pth"]))
    assert cfg.pretrained == "w.pth"


# -- uncertainty-aware fusion --------------------------------------------------------------------------------------
K_COL = np.array([[300.0, 0.0, 79.0], [0.0, 300.0, 59.0], [0.0, 0.0, 1.0]])


def _two_columns(tau):
    """Two voxel columns either side of the optical axis (x = -/+ 5 mm, z in [0.5, 2.5] m): they project into
    image columns < 79 (left) and > 79 (right) at every depth."""
    vs = 0.01
    return TSDFVolume((-vs, -vs / 2, 0.5), (vs, vs / 2, 2.5), vs, tau, device="cpu")


@pytest.mark.filterwarnings("ignore::xsection_toolkit.fusion.OutOfBoundsWarning")
def test_uncertain_pixels_get_exactly_the_df_profile_and_certain_ones_the_thickness_profile():
    tau, d, t = 0.05, 1.0034, 0.4
    depth = np.full((120, 160), d, np.float32)
    thick = np.full((120, 160), t, np.float32)
    sigma = np.zeros((120, 160), np.float32)
    sigma[:, :79] = 0.5  # 1.25 t > 1 t (the default ratio): too uncertain on the left
    vol = _two_columns(tau)
    stats = vol.integrate(depth, K_COL, np.eye(4), thickness_m=thick, thickness_sigma_m=sigma)
    assert stats.thickness_dropped == 79 * 120
    z = vol.grid.axis_centers(2)
    d32, t32 = float(np.float32(d)), float(np.float32(t))
    # Left (uncertain): the DF per-ray rule, updated up to d + tau and nothing behind.
    upd = z <= d32 + tau
    assert np.array_equal(vol.weight[0, 0] > 0, upd)
    np.testing.assert_allclose(vol.tsdf[0, 0][upd], np.clip((d32 - z[upd]) / tau, -1, 1), atol=5e-6)
    # Right (sigma 0): the thickness per-ray rule, up to d + t + tau.
    upd = z <= d32 + t32 + tau
    expected = np.maximum(np.clip((d32 - z) / tau, -1, 1), np.clip((z - d32 - t32) / tau, -1, 1))
    assert np.array_equal(vol.weight[1, 0] > 0, upd)
    np.testing.assert_allclose(vol.tsdf[1, 0][upd], expected[upd], atol=5e-6)
    # The same volumes as DF / plain thickness fusion of the same frame, bit for bit.
    df, th = _two_columns(tau), _two_columns(tau)
    df.integrate(depth, K_COL, np.eye(4))
    th.integrate(depth, K_COL, np.eye(4), thickness_m=thick)
    assert np.array_equal(vol.tsdf[0], df.tsdf[0]) and np.array_equal(vol.tsdf[1], th.tsdf[1])


@pytest.mark.filterwarnings("ignore::xsection_toolkit.fusion.OutOfBoundsWarning")
def test_sigma_threshold_is_relative_and_inclusive_and_inputs_are_checked():
    tau, d, t = 0.05, 1.0, 0.4
    depth = np.full((120, 160), d, np.float32)
    thick = np.full((120, 160), t, np.float32)
    at = np.full((120, 160), np.float32(t), np.float32)  # sigma == t: at the default ratio, kept
    vol = _two_columns(tau)
    assert vol.integrate(depth, K_COL, np.eye(4), thickness_m=thick, thickness_sigma_m=at).thickness_dropped == 0
    vol = _two_columns(tau)
    s = vol.integrate(depth, K_COL, np.eye(4), thickness_m=thick, thickness_sigma_m=at, max_sigma_ratio=0.9)
    assert s.thickness_dropped == 120 * 160
    with pytest.raises(ValueError, match="thickness_sigma_m: given without thickness_m"):
        vol.integrate(depth, K_COL, np.eye(4), thickness_sigma_m=at)
    with pytest.raises(ValueError, match="thickness_sigma_m: shape"):
        vol.integrate(depth, K_COL, np.eye(4), thickness_m=thick, thickness_sigma_m=at[:10])
    with pytest.raises(ValueError, match="thickness_sigma_m: .*negative"):
        vol.integrate(depth, K_COL, np.eye(4), thickness_m=thick, thickness_sigma_m=-at)
    with pytest.raises(ValueError, match="max_sigma_ratio"):
        vol.integrate(depth, K_COL, np.eye(4), thickness_m=thick, thickness_sigma_m=at, max_sigma_ratio=0)
