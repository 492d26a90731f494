"""Array archives a user hands in: truncated, foreign, oversized and pickled ``.npz`` files are a message naming
the file (``dataset_spec/npz.py``), at every reader of frames, predictions and volumes."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from xsection_toolkit.dataset_spec import recordings, sequence
from xsection_toolkit.dataset_spec.npz import NpzError, read_npz


def _frame(path, h=12, w=16):
    rng = np.random.default_rng(1)
    np.savez_compressed(path, depth=rng.random((h, w), dtype=np.float32), K=np.eye(3),
                        world_from_camera=np.eye(4), instance=np.ones((h, w), np.int32))
    return path


@pytest.mark.parametrize("keep", [0, 10, 0.5, -1])
def test_a_truncated_archive_names_the_file(tmp_path, keep):
    path = _frame(tmp_path / "f.npz")
    data = path.read_bytes()
    path.write_bytes(data[: int(keep * len(data)) if isinstance(keep, float) else keep])
    with pytest.raises(NpzError, match=rf"^{path}: not a readable frame \.npz"):
        read_npz(path, what="frame")


def test_a_foreign_zip_a_pickle_and_a_missing_field_are_refused(tmp_path):
    foreign = tmp_path / "foreign.npz"
    with zipfile.ZipFile(foreign, "w") as z:
        z.writestr("readme.txt", "not an array")
    with pytest.raises(NpzError, match=rf"^{foreign}: not a readable"):
        read_npz(foreign)
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, thickness=np.array([{"payload": 1}], dtype=object))
    with pytest.raises(NpzError, match=rf"^{pickled}: not a readable prediction"):
        read_npz(pickled, what="prediction")
    ok = _frame(tmp_path / "ok.npz")
    assert read_npz(ok, ("depth", "K"))["depth"].shape == (12, 16)
    with pytest.raises(NpzError, match=r"lacks field 'thickness' \(has \['K', 'depth', 'instance'"):
        read_npz(ok, ("depth", "thickness"), what="prediction")
    with pytest.raises(FileNotFoundError, match="missing.npz: prediction not found"):
        read_npz(tmp_path / "missing.npz", what="prediction")


def test_the_unpacked_size_is_bounded_before_anything_is_read(tmp_path, monkeypatch):
    bomb = tmp_path / "bomb.npz"
    np.savez_compressed(bomb, depth=np.zeros((1000, 1000), np.float32))  # 4 MB of zeros in a few kB
    assert bomb.stat().st_size < 50_000
    loads = []
    monkeypatch.setattr(np, "load", lambda *a, **k: loads.append(a))
    with pytest.raises(NpzError, match=r"would unpack to 0\.0 GiB \(limit 0\.0 GiB\)"):
        read_npz(bomb, max_bytes=1 << 20)
    assert loads == []  # refused from the zip directory alone


def test_sequence_and_recording_readers_name_a_truncated_frame(tmp_path):
    seq = tmp_path / "seq"
    (seq / sequence.FRAMES_DIR).mkdir(parents=True)
    (seq / sequence.DESCRIPTION).write_text(json.dumps({"objects": [], "table_instance": 0}))
    good, bad = (_frame(sequence.frame_path(seq, i)) for i in (0, 1))
    bad.write_bytes(bad.read_bytes()[:100])
    frames = sequence.load_frames(seq)
    assert next(frames)["depth"].shape == (12, 16)
    with pytest.raises(ValueError, match=rf"^{bad}: not a readable frame"):
        next(frames)
    rec = recordings.open_sequence(seq)
    assert rec.frame(0).depth_m.shape == (12, 16)
    with pytest.raises(ValueError, match=rf"^{bad}: not a readable frame"):
        rec.frame(1)


def test_a_truncated_prediction_stops_reconstruct_with_its_name(tmp_path):
    from xsection_toolkit.experiments.reconstruct import ReconstructError, _thickness

    seq = tmp_path / "seq"
    (seq / sequence.FRAMES_DIR).mkdir(parents=True)
    (seq / sequence.DESCRIPTION).write_text(json.dumps({"objects": []}))
    _frame(sequence.frame_path(seq, 0))
    frame = recordings.open_sequence(seq).frame(0)
    pred = tmp_path / "pred"
    pred.mkdir()
    np.savez_compressed(pred / f"{frame.stem}.npz", thickness=np.full((12, 16), 0.01, np.float32))
    mask = frame.labels > 0
    t, _, skip = _thickness(frame, mask, frame.labels, pred, None, strict=False)
    assert skip is None and np.allclose(t[mask], 0.01)
    path = pred / f"{frame.stem}.npz"
    path.write_bytes(path.read_bytes()[:60])
    with pytest.raises(ReconstructError, match=rf"^{path}: not a readable prediction"):
        _thickness(frame, mask, frame.labels, pred, None, strict=False)
