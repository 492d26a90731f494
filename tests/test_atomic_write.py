"""Shard writes are atomic: a crash in the middle of writing leaves no file under the final name, and a rerun heals.

The crash is injected where it matters: after the temporary file is open and some fields are written, before the
rename. Once in process (an exception from h5py), once as a real crash (the writing process is killed there).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest

from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.pipelines.validate import validate_dataset
from xsection_toolkit.trainer.toydata import write_toy_dataset

W, H, N = 16, 12, 2


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    """Valid samples and attributes of one shard, read back from a toy dataset."""
    root = write_toy_dataset(tmp_path_factory.mktemp("src") / "ds", num_shards=1, per_shard=N, width=W, height=H)
    path = spec.shard_paths(root)[0]
    with h5py.File(path, "r") as h5:
        samples = [spec.read_sample(h5, r) for r in range(N)]
        attrs = {k: h5.attrs[k] for k in h5.attrs if k not in ("num_samples", "crop_width", "crop_height")}
    return samples, attrs


class Crash(RuntimeError):
    pass


def test_exception_mid_write_leaves_nothing_and_rerun_heals(source, tmp_path, monkeypatch):
    samples, attrs = source
    final = tmp_path / "shards" / spec.shard_name(0)
    real = h5py.Group.create_dataset
    seen = []

    def failing(self, name, *a, **kw):
        seen.append((name, sorted(p.name for p in final.parent.iterdir())))
        if len(seen) == 3:
            raise Crash(f"disk full while writing '{name}'")
        return real(self, name, *a, **kw)

    monkeypatch.setattr(h5py.Group, "create_dataset", failing)
    with pytest.raises(Crash):
        spec.write_shard(final, samples, attrs, W, H)
    # While it was being written, only a temporary name existed; after the crash nothing is left behind.
    assert [names for _, names in seen] == [[final.name + f".tmp-{os.getpid()}"]] * 3
    assert list(final.parent.iterdir()) == []
    monkeypatch.setattr(h5py.Group, "create_dataset", real)
    digest = spec.write_shard(final, samples, attrs, W, H)
    assert digest == spec.sha256_file(final) and [p.name for p in final.parent.iterdir()] == [final.name]
    with h5py.File(final, "r") as h5:
        np.testing.assert_array_equal(h5["thickness"][()], np.stack([s["thickness"] for s in samples]))


CRASHER = textwrap.dedent("""
    import os, pickle, signal, sys
    import h5py
    from xsection_toolkit.dataset_spec import shards as spec

    final, blob = sys.argv[1], sys.argv[2]
    samples, attrs, w, h = pickle.load(open(blob, "rb"))
    real, calls = h5py.Group.create_dataset, []

    def dying(self, name, *a, **kw):
        calls.append(name)
        if len(calls) == 3:
            self.file.flush()  # the first fields are on disk: a partial file, as a crash would leave it
            os.kill(os.getpid(), signal.SIGKILL)
        return real(self, name, *a, **kw)

    h5py.Group.create_dataset = dying
    spec.write_shard(final, samples, attrs, w, h)
""")


def test_killed_writer_leaves_no_final_file_and_rerun_heals(source, tmp_path):
    import pickle

    samples, attrs = source
    root = tmp_path / "ds"
    final = root / spec.SHARD_DIR / spec.shard_name(0)
    blob = tmp_path / "samples.pkl"
    blob.write_bytes(pickle.dumps((samples, attrs, W, H)))
    r = subprocess.run([sys.executable, "-c", CRASHER, str(final), str(blob)], capture_output=True, text=True)
    assert r.returncode == -signal.SIGKILL, r.stderr
    left = [p.name for p in final.parent.iterdir()]
    assert not final.exists(), "a killed write left a file under the final name"
    assert len(left) == 1 and left[0].startswith(final.name + ".tmp-"), left
    assert (final.parent / left[0]).stat().st_size > 0  # it did die mid-write, not before it began
    # The rerun writes the shard under its final name; the dead process's temporary file is reported, not listed.
    write_toy_dataset(root, num_shards=1, per_shard=N, width=W, height=H)
    assert final.exists()
    report = validate_dataset(root)
    assert not [p for p in report.problems if "num_items" not in p], report.problems
    assert report.samples == N
    assert report.warnings == [f"{root / spec.SHARD_DIR}: temporary files of an interrupted run: {left}"]
