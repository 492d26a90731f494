"""One run per output folder: the lock file ``OUT/xsection.lock``.

The lock is a small JSON file naming its holder::

    {"pid": 4242, "pid_start": 123456, "host": "login1", "slurm_array": "77" | null,
     "started": 1765790000.1, "started_utc": "2026-12-23 15:50:01 UTC", "command": "xsection dataset ..."}

It is written complete under a temporary name and then hard-linked to its final name, which fails if the name
exists: the create-if-absent of ``O_EXCL``, that also works on NFS and never shows a half-written lock (where a
file system has no hard links, ``O_EXCL`` itself). A second run on the folder is refused with a message naming
the holder. A lock whose holder is gone is taken over with a warning: a process on this machine that no longer
runs (``pid_start``, its start time, tells a reused pid from the holder), or a SLURM array that has left the
queue while its submitter is gone. A holder on another machine with no array cannot be checked from here, so
it is refused, and the message says which file to delete once that run is known to be over.
"""

from __future__ import annotations

import errno
import json
import os
import socket
import sys
import time
from pathlib import Path

from xsection_toolkit.dataset_spec import files

LOCK_FILE = "xsection.lock"
# Errors of os.link that mean "this file system has no hard links", not "the lock exists".
_NO_LINKS = {errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EXDEV, errno.EMLINK, errno.ENOSYS}


class LockedError(RuntimeError):
    """Another run holds the output folder."""


def _pid_start(pid: int) -> int | None:
    """The start time of process ``pid`` (clock ticks after boot, ``/proc/<pid>/stat``), None if unknown."""
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[19])
    except (OSError, ValueError, IndexError):
        return None


def _pid_runs(pid: int, start: int | None) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        pass
    now_start = _pid_start(pid)
    return start is None or now_start is None or now_start == start


def describe(holder: dict) -> str:
    """The holder of a lock in words: pid, host, array, start time, command."""
    parts = [f"pid {holder.get('pid')} on host {holder.get('host')}"]
    if holder.get("slurm_array"):
        parts.append(f"SLURM array {holder['slurm_array']}")
    parts.append(f"since {holder.get('started_utc', '?')}")
    text = ", ".join(parts)
    if holder.get("command"):
        text += f" ({holder['command']})"
    return text


def holder_state(holder: dict, queue=None) -> tuple[bool | None, str]:
    """(alive, why): True when the holder runs, False when it is gone, None when this machine cannot tell.

    ``queue``: a function ``array id -> {task: state} | None`` (squeue; :func:`.slurm.queue_states`).
    """
    pid, host, array = holder.get("pid"), holder.get("host"), holder.get("slurm_array")
    here = host == socket.gethostname()
    pid_alive = here and isinstance(pid, int) and _pid_runs(pid, holder.get("pid_start"))
    if pid_alive:
        return True, f"process {pid} still runs"
    if array:
        if queue is None:
            from xsection_toolkit.pipelines.slurm import queue_states as queue
        queued = queue(str(array))
        if queued is None:
            return None, f"squeue does not answer, so whether SLURM array {array} still runs is unknown"
        if queued:
            return True, (f"SLURM array {array} still has {len(queued)} task(s) in the queue: wait for it, "
                          f"or cancel it with: scancel {array}")
        if here or not isinstance(pid, int):
            return False, f"SLURM array {array} has left the queue and its submitter is gone"
        return None, f"SLURM array {array} has left the queue, but its submitter on {host} cannot be checked"
    if here:
        return False, f"process {pid} no longer runs"
    return None, f"a process on another machine ({host}) cannot be checked from {socket.gethostname()}"


class OutputLock:
    """The lock of one output folder, held by this process (``with OutputLock(out): ...``)."""

    def __init__(self, out: Path, command: str | None = None, flag: str = "--out"):
        self.out = Path(out)
        self.path = self.out / LOCK_FILE
        self.flag = flag
        self.command = command if command is not None else " ".join(["xsection", *sys.argv[1:]])
        self.held = False
        self.keep = False  # left in place on release (a detached SLURM array still renders into the folder)
        self.info: dict = {}

    def _content(self, slurm_array: str | None = None) -> bytes:
        now = time.time()
        self.info = {"pid": os.getpid(), "pid_start": _pid_start(os.getpid()), "host": socket.gethostname(),
                     "slurm_array": slurm_array, "started": self.info.get("started", now),
                     "started_utc": self.info.get("started_utc",
                                                  time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(now))),
                     "command": self.command}
        return json.dumps(self.info, sort_keys=True).encode()

    def _create(self, data: bytes) -> bool:
        """Create the lock with ``data``; False if it exists."""
        tmp = files.temporary_path(self.path, per_thread=True)
        try:
            tmp.write_bytes(data)
            try:
                os.link(tmp, self.path)
                return True
            except FileExistsError:
                return False
            except OSError as exc:
                if exc.errno not in _NO_LINKS:
                    raise
            try:
                fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            except FileExistsError:
                return False
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
            return True
        finally:
            tmp.unlink(missing_ok=True)

    def read(self) -> tuple[dict | None, bytes]:
        """The lock's holder (None for a file that is not a lock of ours) and its raw bytes."""
        try:
            raw = self.path.read_bytes()
        except FileNotFoundError:
            return None, b""
        try:
            holder = json.loads(raw)
        except ValueError:
            return None, raw
        return (holder if isinstance(holder, dict) else None), raw

    def acquire(self, queue=None) -> None:
        """Take the lock, or raise :class:`LockedError` naming the holder; a stale lock is taken over with a
        warning on stderr. ``OSError`` (an unwritable folder, a full disk) propagates."""
        data = self._content()
        for _ in range(3):
            if self._create(data):
                self.held = True
                return
            holder, raw = self.read()
            if not raw and holder is None and not self.path.exists():
                continue  # released meanwhile
            if holder is None:
                raise LockedError(f"{self.flag} {self.out} is locked by {self.path}, which is not a lock this tool "
                                  f"wrote; if no run uses the folder, delete {self.path}")
            alive, why = holder_state(holder, queue)
            if alive is not False:
                gone = "" if alive else f"; if that run is over, delete {self.path}"
                raise LockedError(f"{self.flag} {self.out} is in use by another run: {describe(holder)}; "
                                  f"{why}{gone}")
            if self._take_over(raw):
                print(f"warning: {self.path}: taking over the lock of a run that is gone ({describe(holder)}: "
                      f"{why})", file=sys.stderr)
                self.held = True
                return
        raise LockedError(f"{self.flag} {self.out}: another run keeps taking the lock {self.path}")

    def _take_over(self, stale: bytes) -> bool:
        """Replace the stale lock (``stale``: the bytes judged stale) with ours; False if another run got there
        first. The stale file is moved aside before ours is created, and put back if what was moved is not
        the file judged stale (another run took it over in between)."""
        aside = files.temporary_path(self.path.with_name(LOCK_FILE + ".stale"), per_thread=True)
        try:
            os.rename(self.path, aside)
        except FileNotFoundError:
            return False
        try:
            if aside.read_bytes() != stale:
                try:
                    os.link(aside, self.path)
                except OSError:
                    pass
                return False
            return self._create(self._content())
        finally:
            aside.unlink(missing_ok=True)

    def set_array(self, array_id: str) -> None:
        """Record the SLURM array job that renders for this run (the lock stays valid while it is queued)."""
        if self.held:
            files.write_bytes_atomic(self.path, self._content(str(array_id)))

    def release(self) -> None:
        """Remove the lock if it is still this run's (and not kept for a detached array)."""
        if not self.held or self.keep:
            return
        holder, _ = self.read()
        if holder and holder.get("pid") == os.getpid() and holder.get("host") == socket.gethostname():
            self.path.unlink(missing_ok=True)
        self.held = False

    def __enter__(self) -> "OutputLock":
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()
