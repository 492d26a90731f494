"""Checkpoint loading runs no code: every load route refuses a planted pickle payload, truncated files give an error
naming the file, and what the trainer saves round-trips through the restricted unpickler.

The payload is an object whose ``__reduce__`` touches a marker file: if any route unpickled it the way
``torch.load(weights_only=False)`` does, the marker would exist afterwards.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import pickle
import random
import re

import numpy as np
import pytest
from conftest import require  # noqa: E402 - skips here, fails in CI (XSECTION_REQUIRE_ALL) without torch

torch = require("torch", "pip install -e '.[train]'")
require("torchvision", "pip install -e '.[train]'")

from xsection_toolkit import cli  # noqa: E402
from xsection_toolkit.trainer import checkpoint as ckpt_io  # noqa: E402
from xsection_toolkit.trainer.evaluate import evaluate_checkpoint  # noqa: E402
from xsection_toolkit.trainer.model import XSectionNet  # noqa: E402
from xsection_toolkit.trainer.toydata import write_toy_dataset  # noqa: E402
from xsection_toolkit.trainer.train import TrainConfig, train  # noqa: E402

pytestmark = pytest.mark.torch


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    """One intra-op thread, as in test_trainer.py: the machine's cores are shared."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


class Payload:
    """Unpickling this calls ``Path.touch(marker)``: stands in for any code a crafted checkpoint would run."""

    def __init__(self, marker: pathlib.Path):
        self.marker = marker

    def __reduce__(self):
        return pathlib.Path.touch, (self.marker,)


def _planted(tmp_path, name: str, how: str = "torch"):
    """A file that looks like a toolkit checkpoint (right 'format', a 'model' entry) and carries the payload."""
    marker = tmp_path / f"{name}.ran"
    path = tmp_path / name
    body = {"format": ckpt_io.FORMAT, "model": {"w": torch.zeros(2)}, "config": {"mask_input": None},
            "model_config": {"backbone": "resnet18", "inputs": "ds"}, "extra": Payload(marker)}
    if how == "torch":
        torch.save(body, path)
    elif how == "numpy":
        # An older checkpoint's NumPy RNG array next to the payload: the legacy allowance must not cover it.
        body["rng"] = {"numpy": np.random.get_state()}
        torch.save(body, path)
    else:
        with open(path, "wb") as f:
            pickle.dump(body, f)
    return path, marker


def _routes(tmp_path, path):
    """Every way a command reaches the checkpoint ``path``: (name, call, the file its error must name)."""
    data = [str(tmp_path / "no-such-dataset")]  # each route must fail on the checkpoint before it reads data
    run = tmp_path / f"resume-{path.name}"
    run.mkdir(exist_ok=True)
    (run / "last.pt").write_bytes(path.read_bytes())

    def init_from():
        train(TrainConfig(data=data, out=str(tmp_path / f"ft-{path.name}"), init_from=str(path), pretrained=None,
                          num_workers=0, progress=False))

    def resume():
        train(TrainConfig(data=data, out=str(run), num_workers=0, progress=False), resume=True)

    return [("load", lambda: ckpt_io.load(path), path), ("load_model", lambda: ckpt_io.load_model(path), path),
            ("evaluate_checkpoint", lambda: evaluate_checkpoint(path, data, num_workers=0, progress=False), path),
            ("train --init-from", init_from, path), ("train --resume", resume, run / "last.pt")]


def test_planted_payload_is_live(tmp_path):
    # The control: the unrestricted unpickler does run it, so a missing marker below means "refused", not "inert".
    path, marker = _planted(tmp_path, "live.pt")
    torch.load(path, weights_only=False)
    assert marker.exists()


@pytest.mark.parametrize("how", ["torch", "numpy", "pickle"])
def test_every_load_route_refuses_a_payload(tmp_path, how):
    path, marker = _planted(tmp_path, f"evil-{how}.pt", how)
    for name, route, named in _routes(tmp_path, path):
        try:
            route()
            err = None
        except Exception as exc:  # noqa: BLE001 - checked below, after the marker
            err = exc
        assert not marker.exists(), f"{name} ran the payload of {named.name}"
        assert isinstance(err, ValueError), (name, err)
        msg = str(err)
        assert msg.startswith(f"{named}: "), (name, msg)
        assert "weights_only=False" not in msg and "Traceback" not in msg and "\n" not in msg, (name, msg)
        if how != "pickle":  # a bare pickle is not a torch file at all; the others name what they reference
            assert "refused" in msg and "pathlib" in msg, (name, msg)


@pytest.mark.parametrize("command", ["eval", "predict", "train --init-from", "train --resume"])
def test_commands_report_a_payload_without_running_it(tmp_path, capsys, command):
    # A real dataset: the commands check their data folders first, and the checkpoint must still be what stops them.
    toy = str(write_toy_dataset(tmp_path / "toy", 1, 4, val_every=2))
    path, marker = _planted(tmp_path, "evil.pt")
    run = tmp_path / "run"
    run.mkdir()
    (run / "last.pt").write_bytes(path.read_bytes())
    frame = tmp_path / "frame.npz"
    np.savez(frame, depth=np.ones((8, 8), np.float32), instance=np.ones((8, 8), np.int32))
    argv = {"eval": ["eval", "--checkpoint", str(path), "--data", toy, "--workers", "0"],
            "predict": ["predict", "--checkpoint", str(path), "--frames", str(frame), "--out", str(tmp_path / "p")],
            "train --init-from": ["train", "--data", toy, "--out", str(tmp_path / "ft"), "--init-from",
                                  str(path), "--workers", "0"],
            "train --resume": ["train", "--out", str(run), "--resume", "--workers", "0"]}[command]
    try:
        rc = cli.main(argv)
    finally:
        assert not marker.exists(), f"xsection {command} ran the payload"  # whatever the command raised
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("error: ") and "refused" in err and "Traceback" not in err, err


def _real_payload(tmp_path):
    """What train() hands the saver, from a real network and one real optimiser step."""
    model = XSectionNet("resnet18", "ds", pretrained=None)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    model(torch.rand(2, 2, 96, 128)).square().mean().backward()
    opt.step()
    config = TrainConfig(data=[str(tmp_path / "d")], backbone="resnet18", inputs="ds", decoder="plain",
                         decoder_channels=list(model.decoder_channels), augment={"flip": True}, early_stopping=3)
    return {"model": model.state_dict(), "optimizer": opt.state_dict(),
            "scaler": torch.amp.GradScaler("cuda", enabled=False).state_dict(), "epoch": 1, "batch_in_epoch": 0,
            "step": 1, "best_val_loss": float("inf"), "rng": ckpt_io.rng_state(), "config": dataclasses.asdict(config),
            "model_config": model.config(), "train_mean_thickness": 0.05, "crop_size": [96, 128],
            "depth_scale": 10.0, "scale_unit_px": 10.0, "crop_margin": 1.0, "stale_epochs": 0, "weights_source": "random"}


def _assert_same(a, b, where="ckpt"):
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), where
    elif isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b), where
        for k in a:
            _assert_same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert type(a) is type(b) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same(x, y, f"{where}[{i}]")
    else:
        assert type(a) is type(b) and a == b, (where, a, b)


def test_saved_checkpoint_round_trips_through_the_restricted_unpickler(tmp_path):
    payload = _real_payload(tmp_path)
    path = tmp_path / "last.pt"
    ckpt_io.save(path, payload)
    torch.load(path, weights_only=True)  # the plain restricted unpickler, no allowances
    ck = ckpt_io.load(path)
    assert ck["format"] == ckpt_io.FORMAT
    _assert_same(payload, {k: v for k, v in ck.items() if k != "format"})
    assert TrainConfig.from_dict(ck["config"]) == TrainConfig.from_dict(payload["config"])
    json.dumps(ck["config"])  # the config is plain JSON-able values
    model, _ = ckpt_io.load_model(path)
    _assert_same(payload["model"], model.state_dict())
    # The RNG states restore to the same draws as when saved.
    ckpt_io.set_rng_state(payload["rng"])
    want = (np.random.rand(4), random.random(), torch.rand(4))
    ckpt_io.set_rng_state(ck["rng"])
    got = (np.random.rand(4), random.random(), torch.rand(4))
    assert np.array_equal(want[0], got[0]) and want[1] == got[1] and torch.equal(want[2], got[2])


def test_older_checkpoint_with_numpy_rng_array_still_loads(tmp_path):
    # Written as the saver did before the NumPy state became a tensor: a legacy tuple holding a uint32 array.
    payload = _real_payload(tmp_path)
    payload["rng"]["numpy"] = np.random.get_state()
    path = tmp_path / "old.pt"
    torch.save({"format": ckpt_io.FORMAT, **payload}, path)
    with pytest.raises(pickle.UnpicklingError):
        torch.load(path, weights_only=True)
    ck = ckpt_io.load(path)
    _assert_same(payload["model"], ck["model"])
    ckpt_io.set_rng_state(ck["rng"])
    a = np.random.rand(3)
    np.random.set_state(payload["rng"]["numpy"])
    assert np.array_equal(a, np.random.rand(3))
    ckpt_io.load_model(path)


def test_saver_refuses_what_the_loader_would_refuse(tmp_path):
    payload = _real_payload(tmp_path)
    payload["train_mean_thickness"] = np.float64(0.05)  # a NumPy scalar pickles as a NumPy object
    with pytest.raises(TypeError, match="train_mean_thickness"):
        ckpt_io.save(tmp_path / "bad.pt", payload)
    assert not (tmp_path / "bad.pt").exists()


@pytest.mark.parametrize("keep", [0.5, 0.02, 0.0])
def test_truncated_checkpoint_names_the_file(tmp_path, keep):
    good = tmp_path / "good.pt"
    ckpt_io.save(good, _real_payload(tmp_path))
    data = good.read_bytes()
    path = tmp_path / "cut.pt"
    path.write_bytes(data[: int(len(data) * keep)])
    for load in (ckpt_io.load, ckpt_io.load_model):
        with pytest.raises(ValueError, match=rf"^{re.escape(str(path))}: not a readable X-Section trainer checkpoint") as err:
            load(path)
        assert "\n" not in str(err.value)


def test_not_a_toolkit_checkpoint_names_the_file(tmp_path):
    path = tmp_path / "weights.pt"
    torch.save({"w": torch.zeros(3)}, path)  # a plain state_dict: loads safely, but is none of ours
    with pytest.raises(ValueError, match=rf"^{re.escape(str(path))}: not an X-Section trainer checkpoint"):
        ckpt_io.load(path)


def test_trained_run_resumes_and_fine_tunes_from_its_checkpoints(tmp_path):
    # The real saver end to end: what train() writes is read back by --resume, --init-from and load_model.
    root = tmp_path / "toy"
    cfg = dict(data=[str(write_toy_dataset(root / "train", 1, 4, split="train"))],
               val_data=[str(write_toy_dataset(root / "val", 1, 4, split="val"))], backbone="resnet18",
               inputs="ds", pretrained=None, epochs=5, batch_size=4, num_workers=0, progress=False)
    run = tmp_path / "run"
    train(TrainConfig(out=str(run), max_steps=1, **cfg))
    torch.load(run / "last.pt", weights_only=True)
    assert train(TrainConfig(out=str(run), max_steps=2, **cfg), resume=True)["step"] == 2
    ck = ckpt_io.load(run / "last.pt")
    assert ck["step"] == 2 and json.loads((run / "config.json").read_text()) == ck["config"]
    model, _ = ckpt_io.load_model(run / "best.pt")
    init = {k: v for k, v in cfg.items() if k not in ("backbone", "inputs")}
    assert train(TrainConfig(out=str(tmp_path / "ft"), init_from=str(run / "best.pt"), max_steps=1, **init))["step"] == 1
