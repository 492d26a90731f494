"""SIGINT and SIGTERM: every command stops with a message and exit status 128 + the signal (130, 143).

Outside a render, the handlers raise :class:`Interrupted` at once (a ``KeyboardInterrupt``, so ``except
Exception`` does not swallow it and the CLI turns it into a message). Inside :func:`deferred` (the shard engine
around its Blender work, ``render-scene``) they only record the signal: a signal that arrives while Cycles renders
is otherwise raised inside Cycles' Python render callback, which prints it and carries on, and the run ends with
exit status 0. The engine calls :func:`check` at safe points (after each render, between items, never inside a
shard write), which raises :class:`Interrupted` there. Outside :func:`deferred`, a signal whose handler first
runs inside Blender's own Python (a render of ``tabletop`` or the demo) is raised again, every 0.1 s, until it
lands in toolkit code, so those renders stop after the current one too.

A signal also wakes a watcher thread (``signal.set_wakeup_fd``), which sees it at once even while the main thread
is inside a long render: it prints the first one ("stopping after the current render") and, on the second, runs
the registered hard-stop callbacks (kill worker processes, remove this process's temporaries, release the output
lock) and ends the process with the same exit status, so a render that takes minutes never makes Ctrl-C wait.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time
from typing import Callable, Iterator

#: The signals handled, with their exit status (the shell's 128 + signal number).
SIGNALS = (signal.SIGINT, signal.SIGTERM)


def exit_status(signum: int) -> int:
    """128 + ``signum``: 130 for SIGINT, 143 for SIGTERM."""
    return 128 + int(signum)


class Interrupted(KeyboardInterrupt):
    """The run was stopped by a signal; ``note`` says what was left behind (set by the layer that knows)."""

    def __init__(self, signum: int, note: str = ""):
        super().__init__(signum, note)
        self.signum, self.note = int(signum), note

    @property
    def name(self) -> str:
        """``SIGINT`` or ``SIGTERM``."""
        return signal.Signals(self.signum).name

    @property
    def status(self) -> int:
        """The exit status (:func:`exit_status`)."""
        return exit_status(self.signum)

    def __str__(self) -> str:
        return f"interrupted by {self.name}" + (f": {self.note}" if self.note else "")


class _State:
    def __init__(self) -> None:
        self.signum: int | None = None  # the first signal received since install (or reset)
        self.count = 0  # signals seen by the watcher
        self.raised = False  # Interrupted already raised outside deferred: later signals only count
        self.defer_depth = 0
        self.installed = 0  # nesting of install()
        self.previous: dict[int, object] = {}
        self.previous_fd = -1
        self.pipe: tuple[int, int] | None = None
        self.woken = threading.Event()
        self.hard_stops: list[Callable[[], None]] = []
        self.announce = True
        self.messages: list[str] = []  # what the first signal does, innermost last (deferred(message=...))
        self.lock = threading.RLock()  # re-entrant: the handler may run while the main thread holds it
        self.generation = 0  # of the installed handlers: a watcher of an earlier install ignores what it reads
        self.self_trips = 0  # wake-up bytes written by _retrip, not by a signal
        self.hard_stopping = False  # a second signal is ending the process (the watcher thread's _hard_stop)


_state = _State()


def requested() -> int | None:
    """The signal that asked this process to stop, or None."""
    return _state.signum


def await_hard_stop() -> None:
    """Block this thread for good while a second signal ends the process (the watcher thread's hard stop kills
    the workers, then exits with 128 + the signal): what the killed workers make another thread see, a broken
    pool, is no outcome of its own to report first."""
    if _state.hard_stopping:
        threading.Event().wait()


def check(note: str = "") -> None:
    """Raise :class:`Interrupted` if a signal asked this process to stop (call at safe points only)."""
    if _state.signum is not None:
        _state.raised = True
        raise Interrupted(_state.signum, note)


def wait(timeout_s: float) -> bool:
    """Sleep up to ``timeout_s`` seconds, returning early (True) when a signal arrives."""
    if _state.signum is not None:
        return True
    return _state.woken.wait(timeout_s)


#: Where Blender's own Python lives (its bundled scripts and add-ons, Cycles' render callback among them).
_BLENDER_CODE = f"{os.sep}bpy{os.sep}"


def _inside_blender(frame) -> bool:
    """True while ``frame`` (or a caller of it) is Blender's Python: an exception raised there is printed and
    dropped by Blender's callback machinery."""
    while frame is not None:
        if _BLENDER_CODE in frame.f_code.co_filename:
            return True
        frame = frame.f_back
    return False


def _handler(signum, frame) -> None:
    with _state.lock:
        if _state.signum is None:
            _state.signum = signum
            _state.woken.set()
    if _state.defer_depth or _state.raised:
        return
    if _inside_blender(frame):
        return  # the re-trip thread calls again until the main thread is back in code that can take it
    _state.raised = True
    raise Interrupted(_state.signum)


def _retrip(generation: int) -> None:
    """Outside :func:`deferred`, a signal that arrived while Blender renders (its handler then runs inside
    Blender's Python, which drops the exception) is raised again every 0.1 s until it lands in toolkit code:
    a render outside the shard engine (a tabletop sequence, the demo) still stops after its current render."""
    import _thread

    while True:
        time.sleep(0.1)
        with _state.lock:
            if generation != _state.generation or _state.raised or _state.defer_depth or _state.signum is None:
                return
            _state.self_trips += 1  # the wake-up byte this writes is not a second signal
            signum = _state.signum
        _thread.interrupt_main(signum)


def _hard_stop(signum: int) -> None:
    _state.hard_stopping = True  # from here on another thread may wait for the exit below (await_hard_stop)
    try:
        for stop in list(_state.hard_stops):
            try:
                stop()
            except Exception:  # noqa: BLE001 - the process ends either way; one failed clean-up must not keep it up
                pass
        if _state.announce:
            print(f"\n{signal.Signals(signum).name} again: stopped at once", file=sys.stderr, flush=True)
    finally:  # even if stderr is gone: nothing may keep the process up after this
        os._exit(exit_status(signum))


def _watch(read_fd: int, generation: int) -> None:
    while True:
        try:
            data = os.read(read_fd, 64)
        except OSError:
            data = b""
        if not data:  # uninstall closed the write end
            os.close(read_fd)
            return
        for signum in data:
            if signum not in SIGNALS:
                continue
            with _state.lock:
                if generation != _state.generation:
                    continue  # a signal of handlers already uninstalled (it was handled there)
                if _state.self_trips:
                    _state.self_trips -= 1
                    continue
                _state.count += 1
                count = _state.count
                if _state.signum is None:
                    _state.signum = signum
                _state.woken.set()
            if count == 1 and _state.announce and _state.defer_depth > 0:
                what = _state.messages[-1] if _state.messages else "stopping after the current render"
                print(f"\n{signal.Signals(signum).name}: {what} (again to stop at once)", file=sys.stderr,
                      flush=True)
            if count == 1 and not _state.defer_depth and not _state.raised:
                threading.Thread(target=_retrip, args=(generation,), name="xsection-signal-retrip",
                                 daemon=True).start()
            elif count >= 2:
                _hard_stop(_state.signum or signum)


def install(announce: bool = True, override_ignored: bool = False, defer: bool = False) -> bool:
    """Install the handlers in this (main) thread; returns False where it cannot (another thread).

    Nested calls only count; :func:`uninstall` restores the previous handlers after the outermost one.
    ``override_ignored``: take SIGINT even where it is ignored (worker processes started with it blocked or
    ignored by their parent); otherwise an ignored SIGINT (a job started in the background by a shell) stays
    ignored, as the shell meant. ``defer``: this process never raises on a signal, only records it for
    :func:`check` (a worker process, whose idle wait for work must not end in a traceback).
    """
    if threading.current_thread() is not threading.main_thread():
        return False
    _state.installed += 1
    if defer:
        _state.defer_depth += 1  # for good: nothing outside raises, a second signal still stops at once
    if _state.installed > 1:
        return True
    _state.announce = announce
    for signum in SIGNALS:
        current = signal.getsignal(signum)
        _state.previous[signum] = current
        if signum == signal.SIGINT and current == signal.SIG_IGN and not override_ignored:
            continue
        signal.signal(signum, _handler)
    r, w = os.pipe()
    os.set_blocking(w, False)
    _state.pipe = (r, w)
    _state.previous_fd = signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    threading.Thread(target=_watch, args=(r, _state.generation), name="xsection-signals", daemon=True).start()
    return True


def uninstall() -> None:
    """Undo the outermost :func:`install` (the previous handlers and wake-up fd come back; state is reset)."""
    if threading.current_thread() is not threading.main_thread() or _state.installed == 0:
        return
    _state.installed -= 1
    if _state.installed:
        return
    signal.set_wakeup_fd(_state.previous_fd)
    with _state.lock:
        _state.generation += 1
    for signum, previous in _state.previous.items():
        signal.signal(signum, previous if previous is not None else signal.SIG_DFL)
    if _state.pipe:
        os.close(_state.pipe[1])  # the watcher reads EOF, closes its end and ends
    reset()
    _state.pipe, _state.previous = None, {}


def reset() -> None:
    """Forget a received signal (for a caller that handled it and goes on)."""
    with _state.lock:
        _state.signum, _state.count, _state.raised, _state.self_trips = None, 0, False, 0
        _state.woken.clear()


@contextlib.contextmanager
def installed(announce: bool = True) -> Iterator[None]:
    """:func:`install` for the block."""
    ok = install(announce)
    try:
        yield
    finally:
        if ok:
            uninstall()


@contextlib.contextmanager
def deferred(note: str = "", message: str | None = None) -> Iterator[None]:
    """Signals in the block are recorded, not raised (installing the handlers if needed); a block that ends
    normally after one arrived raises :class:`Interrupted`. Use around Blender work, with :func:`check` at safe
    points. ``message``: what the first signal is announced to do (default: stop after the current render)."""
    ok = install()  # False outside the main thread, which then neither takes signals nor defers them
    if ok:
        _state.defer_depth += 1
        if message:
            _state.messages.append(message)
    try:
        yield
    finally:
        pending = _state.signum
        if ok:
            _state.defer_depth -= 1
            if message:
                _state.messages.remove(message)
            uninstall()
    if pending is not None:
        _state.raised = True
        raise Interrupted(pending, note)


@contextlib.contextmanager
def on_hard_stop(callback: Callable[[], None]) -> Iterator[None]:
    """Run ``callback`` if a second signal ends the process at once (inside the block)."""
    _state.hard_stops.append(callback)
    try:
        yield
    finally:
        with contextlib.suppress(ValueError):
            _state.hard_stops.remove(callback)


@contextlib.contextmanager
def blocked() -> Iterator[None]:
    """Block SIGINT and SIGTERM in this thread for the block: processes started inside inherit the block and
    take the signals only once their handlers are in place (:func:`unblock`); one that arrives meanwhile waits."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def unblock() -> None:
    """Take SIGINT and SIGTERM again in this thread (a worker started inside :func:`blocked`)."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, SIGNALS)
