"""Atomic file writes: the one temporary name, the fsync and the rename, and which temporaries are stale.

Every writer in the toolkit writes ``path`` through :func:`atomic_write`: the data go to a temporary file in the
same folder (so the rename stays on one file system), are flushed to disk, and replace ``path`` in one
``os.replace``. A reader therefore sees the old file or the complete new one, never half of either; a crash
leaves at most a temporary file, which :func:`is_stale_temporary` recognises once its process is gone.

Temporary names (the shard spec documents the first form for shards):

- ``<name>.tmp-<pid>``: one writer of ``path`` per process (shards, manifests, checkpoints);
- ``<name>.tmp-<pid>-<thread>``: with ``per_thread``, for files that several threads of one process may write
  at once (progress files, shared caches);
- ``<stem>.tmp-<pid>[-<thread>]<suffix>``: with ``keep_suffix``, for writers that choose the format from the
  name's suffix (``numpy.savez`` appends ``.npz`` otherwise, ``cv2.imwrite`` picks the encoder from it).

The process id makes the name safe against concurrent writers in other processes (each writes its own
temporary file; the last rename wins with a complete file) and tells a sweep whose temporary it is.
"""

from __future__ import annotations

import os
import re
import threading
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

#: The marker between a file's name (or stem) and the writing process's id.
TMP_MARKER = ".tmp-"
# <name>.tmp-<pid>, optionally -<thread id>, optionally a kept suffix such as ``.npz`` (no further dots).
_TEMPORARY_RE = re.compile(r".+\.tmp-(\d+)(?:-\d+)?(?:\.[^.]+)?")


def temporary_path(path: Path | str, keep_suffix: bool = False, per_thread: bool = False) -> Path:
    """The temporary name :func:`atomic_write` writes ``path`` under, in ``path``'s folder.

    Parameters
    ----------
    path : Path or str
        The final file.
    keep_suffix : bool
        End the temporary name with ``path``'s suffix (``a.npz`` -> ``a.tmp-<pid>.npz``).
    per_thread : bool
        Add the thread's id, for files that several threads of one process may write at once.

    Returns
    -------
    Path
    """
    path = Path(path)
    token = f"{TMP_MARKER}{os.getpid()}" + (f"-{threading.get_ident()}" if per_thread else "")
    if keep_suffix and path.suffix:
        return path.with_name(path.stem + token + path.suffix)
    return path.with_name(path.name + token)


def temporary_pid(path: Path | str) -> int | None:
    """The id of the process that writes the temporary file ``path``, or None if it is not one of ours."""
    m = _TEMPORARY_RE.fullmatch(Path(path).name)
    return int(m.group(1)) if m else None


def is_stale_temporary(path: Path | str) -> bool:
    """True for a temporary file (:func:`temporary_path` form) whose writing process no longer runs here.

    Only this machine's processes can be checked: a live pid, or one reused by another user's process, keeps
    its file (a temporary on a shared file system may belong to a process on another node).
    """
    pid = temporary_pid(path)
    if pid is None:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:  # alive, someone else's
        return False
    return False


def fsync_file(path: Path | str) -> None:
    """Flush ``path``'s data to the disk (after its writer closed it)."""
    with open(path, "rb") as fh:
        os.fsync(fh.fileno())


@contextmanager
def atomic_write(path: Path | str, keep_suffix: bool = False, per_thread: bool = False, fsync: bool = True,
                 mode: int | None = None) -> Iterator[Path]:
    """Write ``path`` atomically: yields the temporary path to write and closes it; then fsync, ``os.replace``.

    On any error inside the block (or in the fsync or rename) the temporary file is removed and ``path`` is left
    as it was; the error propagates.

    Parameters
    ----------
    path : Path or str
        The final file; its folder must exist.
    keep_suffix, per_thread : bool
        The temporary name's form (:func:`temporary_path`).
    fsync : bool
        Flush the data to disk before the rename (off only for files rewritten every few seconds, such as
        progress files, where a lost update is rewritten anyway).
    mode : int or None
        Permission bits to give the file (e.g. ``0o644`` for a cache other users' jobs read); None keeps what
        the writer made.

    Yields
    ------
    Path
        Where the block writes the data (the file must be closed when the block ends).
    """
    path = Path(path)
    tmp = temporary_path(path, keep_suffix=keep_suffix, per_thread=per_thread)
    try:
        yield tmp
        if fsync:
            fsync_file(tmp)
        if mode is not None:
            os.chmod(tmp, mode)
        os.replace(tmp, path)
    finally:
        # After the rename the name is gone; otherwise this is the partial file of a failed write.
        tmp.unlink(missing_ok=True)


def write_bytes_atomic(path: Path | str, data: bytes, per_thread: bool = False, fsync: bool = True,
                       mode: int | None = None) -> None:
    """Write ``data`` to ``path`` through :func:`atomic_write`."""
    with atomic_write(path, per_thread=per_thread, fsync=fsync, mode=mode) as tmp:
        tmp.write_bytes(data)


def write_text_atomic(path: Path | str, text: str, per_thread: bool = False, fsync: bool = True) -> None:
    """Write ``text`` to ``path`` (as :meth:`pathlib.Path.write_text`) through :func:`atomic_write`."""
    with atomic_write(path, per_thread=per_thread, fsync=fsync) as tmp:
        tmp.write_text(text)
