"""Backgrounds handed to a pipeline at the camera's size, made on a helper thread while Cycles renders.

A :class:`BackgroundFeed` wraps one background source (``pipelines/backgrounds.py``) for one camera: each
frame is fitted to the render size once (``compose.fit_background``) and kept in a small cache, and the next
sample's frame can be fitted ahead on one helper thread (NumPy and OpenCV release the GIL, so it overlaps the
render). A source that makes a window of a frame at the camera's size (the procedural rooms,
``supports_window``) is asked for the crop's window only: a fraction of a frame's cost, so neither cached nor
fitted ahead, only made on the helper thread while the RGB pass renders (:meth:`window_async`).
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

from xsection_toolkit.pipelines import compose
from xsection_toolkit.pipelines.sources import NO_BACKGROUND, load_background_source

#: Fitted frames kept: procedural frames cost about 0.1 s to ray-cast and NYU frames a file read.
CACHE_FRAMES = 64
#: Frames fitted ahead and not asked for yet, at most (a prefetch nobody asked for is dropped first).
PENDING_FRAMES = 2


class BackgroundFeed:
    """The frames of ``source`` fitted to a ``width`` x ``height`` camera (``resize``: enlarge smaller frames).

    Each frame is ``(rgb (H, W, 3) uint8, depth (H, W) float32 m, id str)``. A frame that does not fit the
    camera raises ``ValueError`` naming the source, the frame and ``background``; :meth:`check` asks for the
    first one, so that happens before anything is rendered.
    """

    def __init__(self, source, width: int, height: int, resize: bool = False):
        self.source, self.width, self.height, self.resize = source, width, height, resize
        #: Whether a window is made alone (each of its pixels exactly the whole frame's).
        self.windowed = (getattr(source, "supports_window", False)
                         and (source.width, source.height) == (width, height))
        self._fitted: dict[int, tuple] = {}
        self._pending: dict[int, Future] = {}
        self._helper: ThreadPoolExecutor | None = None

    def __len__(self) -> int:
        return len(self.source)

    def check(self) -> None:
        """Fit the first frame of a whole-frame source (a frame of the wrong size fails here, not mid-shard)."""
        if len(self.source) and not self.windowed:
            self.get(0)

    def get(self, background_id: int, window: tuple[int, int, int, int] | None = None) -> tuple:
        """(rgb, depth_m, id) of frame ``background_id`` at the camera's size.

        ``window`` (x0, y0, x1, y1) px: only that part is needed. With :attr:`windowed` only it is made (the
        arrays are 0 elsewhere; each pixel in it is the whole frame's); otherwise the whole frame, cached.
        """
        if window is not None and self.windowed:
            bg = self.source.get(background_id, window)
            return bg.rgb, bg.depth_m, bg.id
        if background_id not in self._fitted:
            pending = self._pending.pop(background_id, None)
            fitted = pending.result() if pending is not None else self._fit(background_id)
            if len(self._fitted) >= CACHE_FRAMES:
                self._fitted.pop(next(iter(self._fitted)))
            self._fitted[background_id] = fitted
        return self._fitted[background_id]

    def window_async(self, background_id: int, window: tuple[int, int, int, int]) -> Future:
        """Start making ``window`` of frame ``background_id`` on the helper thread (a :attr:`windowed` source
        only); the Future's result is what :meth:`get` returns for it."""
        if not self.windowed:
            raise ValueError(f"{self.source.name}: makes no windows")
        return self._thread().submit(self.get, background_id, window)

    def prefetch(self, background_id: int) -> None:
        """Start fitting frame ``background_id`` on the helper thread; :meth:`get` then waits for it (and raises
        what it raised). A no-op for a frame cached or pending already."""
        if background_id in self._fitted or background_id in self._pending:
            return
        if len(self._pending) >= PENDING_FRAMES:
            self._pending.pop(next(iter(self._pending)))
        self._pending[background_id] = self._thread().submit(self._fit, background_id)

    def wait(self) -> None:
        """Block until every frame :meth:`prefetch` started is fitted (a benchmark charges it to the sample that
        started it); a failed fit raises later, in :meth:`get`."""
        for pending in list(self._pending.values()):
            pending.exception()

    def _thread(self) -> ThreadPoolExecutor:
        if self._helper is None:
            self._helper = ThreadPoolExecutor(1, thread_name_prefix="xsection-background")
        return self._helper

    def _fit(self, background_id: int) -> tuple[np.ndarray, np.ndarray, str]:
        bg = self.source.get(background_id)
        rgb, depth = compose.fit_background(bg.rgb, bg.depth_m, self.width, self.height, self.resize,
                                            where=f"{self.source.name}: {bg.id}: field 'background'")
        return rgb, depth, bg.id


def background_feed(config: dict) -> BackgroundFeed | None:
    """The feed of a dataset config's ``background`` at its ``image`` size (None for ``type: none``), its first
    frame checked: a frame that does not fit the camera fails here, before any render.

    Procedural rooms are made at the camera's size from the config's seed unless the section says otherwise;
    ``background.resize`` lets a smaller frame be enlarged.
    """
    bg = dict(config["background"])
    resize = bool(bg.pop("resize", False))
    if bg["type"] == NO_BACKGROUND:
        return None
    width, height = config["image"]["width"], config["image"]["height"]
    if bg["type"] == "procedural":
        bg.setdefault("width", width)
        bg.setdefault("height", height)
        bg.setdefault("seed", config["seed"])
    feed = BackgroundFeed(load_background_source(bg), width, height, resize)
    feed.check()
    return feed
