"""Shard writes are atomic: a crash in the middle of writing leaves no file under the final name, and a rerun heals.

The crash is injected where it matters: after the temporary file is open and some fields are written, before the
rename. Once in process (an exception from h5py), once as a real crash (the writing process is killed there).
Then the helper every writer uses (``dataset_spec/files.py``): complete content or the old file, the temporary
removed on error, names that carry the process id, and which temporaries a sweep may remove.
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

from xsection_toolkit.dataset_spec import files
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


# --- the helper every writer goes through (xsection_toolkit.dataset_spec.files) ------------------------------------


def _dead_pid() -> int:
    """The id of a process that has exited (and been reaped)."""
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_atomic_write_replaces_the_target_with_the_complete_content(tmp_path):
    target = tmp_path / "data.bin"
    target.write_bytes(b"old")
    payload = bytes(range(256)) * 4096
    with files.atomic_write(target) as tmp:
        assert tmp.parent == target.parent and tmp != target
        with open(tmp, "wb") as fh:
            fh.write(payload[:1000])
            assert target.read_bytes() == b"old"  # readers see the old file until the rename
            fh.write(payload[1000:])
    assert target.read_bytes() == payload
    assert [p.name for p in tmp_path.iterdir()] == ["data.bin"]


@pytest.mark.parametrize("existing", [b"old", None])
def test_atomic_write_error_removes_the_temporary_and_leaves_the_target(tmp_path, existing):
    target = tmp_path / "data.json"
    if existing is not None:
        target.write_bytes(existing)
    with pytest.raises(Crash):
        with files.atomic_write(target) as tmp:
            tmp.write_bytes(b'{"half": ')
            raise Crash("disk full")
    assert not tmp.exists()
    if existing is None:
        assert list(tmp_path.iterdir()) == []
    else:
        assert target.read_bytes() == existing and [p.name for p in tmp_path.iterdir()] == ["data.json"]


def test_atomic_write_error_before_the_file_exists_leaves_nothing(tmp_path):
    target = tmp_path / "a.png"
    with pytest.raises(OSError):
        with files.atomic_write(target, keep_suffix=True):
            raise OSError("encoder failed before writing anything")
    assert list(tmp_path.iterdir()) == []


def test_temporary_names_carry_the_process_and_keep_the_suffix_when_asked(tmp_path):
    target = tmp_path / "frame_0001.npz"
    pid = os.getpid()
    assert files.temporary_path(target) == tmp_path / f"frame_0001.npz.tmp-{pid}"
    assert files.temporary_path(target, keep_suffix=True) == tmp_path / f"frame_0001.tmp-{pid}.npz"
    assert files.temporary_path(target, keep_suffix=True).suffix == ".npz"  # savez and imwrite see the format
    # Shards keep the spec's documented temporary name.
    assert files.temporary_path(tmp_path / spec.shard_name(3)).name == spec.shard_name(3) + f".tmp-{pid}"
    for kw in ({}, {"keep_suffix": True}, {"per_thread": True}, {"keep_suffix": True, "per_thread": True}):
        assert files.temporary_pid(files.temporary_path(target, **kw)) == pid, kw
    assert files.temporary_pid(target) is None
    assert files.temporary_pid(tmp_path / "notes.tmp") is None


def test_per_thread_temporaries_differ_so_concurrent_writers_never_share_one(tmp_path):
    import threading

    target = tmp_path / "cache.bin"
    names, barrier = {}, threading.Barrier(4)

    def write(k: int) -> None:
        names[k] = files.temporary_path(target, per_thread=True)
        barrier.wait()  # all four temporaries exist at once
        files.write_bytes_atomic(target, bytes([k]) * 100_000, per_thread=True)

    threads = [threading.Thread(target=write, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(set(names.values())) == 4 and all(str(os.getpid()) in n.name for n in names.values())
    data = target.read_bytes()
    assert len(data) == 100_000 and len(set(data)) == 1  # one writer's complete content, never a mix
    assert [p.name for p in tmp_path.iterdir()] == ["cache.bin"]


def test_stale_temporaries_are_those_of_dead_processes(tmp_path):
    from xsection_toolkit.pipelines.engine import sweep_stale_temporaries

    dead, live = _dead_pid(), os.getpid()
    (tmp_path / spec.SHARD_DIR).mkdir()
    stale = [tmp_path / spec.SHARD_DIR / f"{spec.shard_name(1)}.tmp-{dead}", tmp_path / f"manifest.json.tmp-{dead}",
             tmp_path / f"preview.tmp-{dead}.png", tmp_path / f"cache.bin.tmp-{dead}-140230"]
    kept = [tmp_path / spec.SHARD_DIR / f"{spec.shard_name(2)}.tmp-{live}", tmp_path / "notes.tmp",
            tmp_path / spec.SHARD_DIR / spec.shard_name(0)]
    for p in stale + kept:
        p.write_bytes(b"x")
    assert all(files.is_stale_temporary(p) for p in stale)
    assert not any(files.is_stale_temporary(p) for p in kept)
    assert sorted(sweep_stale_temporaries(tmp_path)) == sorted(stale)
    assert all(p.exists() for p in kept) and not any(p.exists() for p in stale)
