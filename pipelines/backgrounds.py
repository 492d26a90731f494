"""RGB-D background sources: NYU Depth v2 (labeled .mat), folders of image pairs, procedural rooms.

The procedural rooms live in :mod:`xsection_toolkit.pipelines.rooms`, which builds on this module;
:func:`xsection_toolkit.pipelines.sources.load_background_source` makes any of the three from a spec.

Every source is a :class:`BackgroundSource`: ``len(source)`` frames, ``source.get(i)`` returns a
:class:`Background`. Cameras follow :mod:`xsection_toolkit.dataset_spec.camera` (OpenCV axes, pixel centres at integer
coordinates, planar depth in metres with 0 = missing).
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import cv2
import h5py
import numpy as np

from xsection_toolkit.dataset_spec.camera import NYU_K, CameraError, check_intrinsics

NYU_WIDTH, NYU_HEIGHT = 640, 480
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


class BackgroundError(ValueError):
    """A background source cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class Background:
    """One RGB-D frame.

    Attributes
    ----------
    rgb : (H, W, 3) uint8, RGB
    depth_m : (H, W) float32, planar depth in metres, 0 where missing
    K : (3, 3) float64, intrinsics of both images
    id : str, unique within its source
    """

    rgb: np.ndarray
    depth_m: np.ndarray
    K: np.ndarray
    id: str

    def __post_init__(self) -> None:
        if self.rgb.dtype != np.uint8 or self.rgb.ndim != 3 or self.rgb.shape[2] != 3:
            raise BackgroundError(f"{self.id}: rgb must be (H, W, 3) uint8, got {self.rgb.shape} {self.rgb.dtype}")
        if self.depth_m.dtype != np.float32 or self.depth_m.shape != self.rgb.shape[:2]:
            raise BackgroundError(
                f"{self.id}: depth_m must be {self.rgb.shape[:2]} float32, "
                f"got {self.depth_m.shape} {self.depth_m.dtype}"
            )

    @property
    def width(self) -> int:
        """Image width in pixels."""
        return int(self.rgb.shape[1])

    @property
    def height(self) -> int:
        """Image height in pixels."""
        return int(self.rgb.shape[0])


@runtime_checkable
class BackgroundSource(Protocol):
    """Indexed RGB-D frames: ``len(src)``, ``src.name`` and ``src.get(i)`` for ``0 <= i < len(src)``.

    A source that can make part of a frame alone sets ``supports_window = True`` and takes
    ``get(i, window=(x0, y0, x1, y1))``: the arrays keep the frame's size, 0 outside the window, and every pixel
    inside it is the whole frame's (as :class:`~xsection_toolkit.pipelines.rooms.ProceduralBackgrounds`).
    """

    name: str

    def __len__(self) -> int: ...

    def get(self, i: int) -> Background:
        """Frame ``i``; raises IndexError outside ``[0, len(src))``."""
        ...


def frame_index(i: int, n: int, name: str) -> int:
    """``i`` as an int, or IndexError naming source ``name`` if it is not a frame index in ``[0, n)``."""
    if not isinstance(i, (int, np.integer)) or not 0 <= i < n:
        raise IndexError(f"{name}: frame index {i!r} out of range [0, {n})")
    return int(i)


def _clean_depth(depth: np.ndarray) -> np.ndarray:
    """(H, W) float32 metres with NaN, infinite and negative values set to 0 (missing)."""
    d = np.asarray(depth, dtype=np.float32)
    return np.where(np.isfinite(d) & (d > 0), d, np.float32(0)).astype(np.float32)


def checked_K(K, width: int, height: int, where: str) -> np.ndarray:
    """(3, 3) float64 intrinsics ``K`` for a ``width`` x ``height`` frame, or :class:`BackgroundError` naming
    ``where`` (:func:`~xsection_toolkit.dataset_spec.camera.check_intrinsics`)."""
    K = np.asarray(K, dtype=np.float64)
    try:
        check_intrinsics(K, width, height, where)
    except CameraError as e:
        raise BackgroundError(str(e)) from e
    return K


# -------------------------------------------------------------------------------------------- NYU


class NYUBackgrounds:
    """NYU Depth v2 labeled frames from ``nyu_depth_v2_labeled.mat`` (MATLAB v7.3, i.e. HDF5).

    h5py sees every MATLAB axis reversed: ``images`` is (N, 3, W, H) uint8 and ``depths`` / ``rawDepths``
    (N, W, H) float32 metres, so frame ``i`` is ``images[i].transpose(2, 1, 0)`` (H, W, 3) and
    ``depths[i].T`` (H, W). ``depths`` is in-painted; ``rawDepths`` keeps the sensor's holes (0).

    The file is checked when the source is made and then opened lazily, once per process (an h5py handle
    must not cross a fork), reading one frame per :meth:`get`.

    Parameters
    ----------
    mat_path : Path
    depth_key : ``"depths"`` or ``"rawDepths"``
    K : (3, 3) float64 or None
        Intrinsics; default ``NYU_K``, which only fits 640 x 480 frames.
    """

    DEPTH_KEYS = ("depths", "rawDepths")

    def __init__(self, mat_path: Path, depth_key: str = "depths", K: np.ndarray | None = None) -> None:
        self.path = Path(mat_path).expanduser()
        if depth_key not in self.DEPTH_KEYS:
            raise BackgroundError(f"backgrounds.depth_key: expected one of {self.DEPTH_KEYS}, got {depth_key!r}")
        self.depth_key = depth_key
        self.name = f"nyu:{self.path.name}:{depth_key}"
        self._file: h5py.File | None = None
        self._pid: int | None = None
        self._n, self.width, self.height = self._validate()
        if K is None and (self.width, self.height) != (NYU_WIDTH, NYU_HEIGHT):
            raise BackgroundError(
                f"{self.path}: frames are {self.width}x{self.height}, NYU_K fits 640x480 only; pass K explicitly"
            )
        self.K = checked_K(NYU_K if K is None else K, self.width, self.height, f"{self.path}: K")

    def _open(self) -> h5py.File:
        if not self.path.is_file():
            raise BackgroundError(f"{self.path}: NYU .mat file does not exist")
        if not h5py.is_hdf5(self.path):
            raise BackgroundError(
                f"{self.path}: not an HDF5 file; expected the MATLAB v7.3 nyu_depth_v2_labeled.mat "
                "(older .mat versions are not HDF5: re-save with -v7.3)"
            )
        try:
            return h5py.File(self.path, "r")
        except OSError as e:
            raise BackgroundError(f"{self.path}: cannot open as HDF5 (corrupt or truncated?): {e}") from e

    def _validate(self) -> tuple[int, int, int]:
        with self._open() as f:
            img = self._dataset(f, "images")
            dep = self._dataset(f, self.depth_key)
            if img.ndim != 4 or img.shape[1] != 3 or img.dtype != np.uint8:
                raise BackgroundError(
                    f"{self.path}: field 'images' must be (N, 3, W, H) uint8 (MATLAB axes reversed), "
                    f"got {img.shape} {img.dtype}"
                )
            n, _, w, h = img.shape
            if dep.shape != (n, w, h) or dep.dtype.kind != "f":
                raise BackgroundError(
                    f"{self.path}: field '{self.depth_key}' must be ({n}, {w}, {h}) float to match 'images' "
                    f"{img.shape}, got {dep.shape} {dep.dtype}"
                )
            if n == 0:
                raise BackgroundError(f"{self.path}: field 'images' holds no frames")
            return int(n), int(w), int(h)

    def _dataset(self, f: h5py.File, key: str) -> h5py.Dataset:
        if key not in f:
            raise BackgroundError(f"{self.path}: field '{key}' missing (found: {sorted(f.keys())})")
        obj = f[key]
        if not isinstance(obj, h5py.Dataset):
            raise BackgroundError(f"{self.path}: field '{key}' is a group, expected an array")
        return obj

    def _handle(self) -> h5py.File:
        if self._file is None or self._pid != os.getpid():
            self._file, self._pid = self._open(), os.getpid()
        return self._file

    def __len__(self) -> int:
        return self._n

    def get(self, i: int) -> Background:
        """Frame ``i``: ``images[i]`` and the chosen depth field, read from the file."""
        i = frame_index(i, self._n, self.name)
        f = self._handle()
        try:
            rgb = np.ascontiguousarray(f["images"][i].transpose(2, 1, 0))
            depth = _clean_depth(f[self.depth_key][i].T)
        except (OSError, KeyError) as e:
            raise BackgroundError(f"{self.path}: cannot read frame {i} of 'images'/'{self.depth_key}': {e}") from e
        return Background(rgb, np.ascontiguousarray(depth), self.K.copy(), f"nyu/{i:04d}")

    def close(self) -> None:
        """Close this process's file handle (a later :meth:`get` reopens it)."""
        if self._file is not None and self._pid == os.getpid():
            self._file.close()
        self._file = None

    def __getstate__(self) -> dict:
        # Pickled into worker processes: the handle stays behind and each process reopens the file.
        state = self.__dict__.copy()
        state["_file"], state["_pid"] = None, None
        return state


# ----------------------------------------------------------------------------------------- folder


def _read_intrinsics(root: Path) -> np.ndarray | None:
    """K from ``root/intrinsics.json`` (``{"K": [[...]]}`` or ``{"fx", "fy", "cx", "cy"}``) or ``root/K.txt``."""
    js, txt = root / "intrinsics.json", root / "K.txt"
    if js.is_file():
        try:
            data = json.loads(js.read_text())
            if "K" in data:
                return np.asarray(data["K"], dtype=np.float64)
            return np.array([[data["fx"], 0, data["cx"]], [0, data["fy"], data["cy"]], [0, 0, 1]], dtype=np.float64)
        except (ValueError, KeyError, TypeError) as e:
            raise BackgroundError(f"{js}: expected {{\"K\": 3x3}} or {{\"fx\", \"fy\", \"cx\", \"cy\"}} ({e})") from e
    if txt.is_file():
        try:
            K = np.loadtxt(txt, dtype=np.float64)
        except ValueError as e:
            raise BackgroundError(f"{txt}: expected 3 rows of 3 numbers ({e})") from e
        if K.shape != (3, 3):
            raise BackgroundError(f"{txt}: expected 3 rows of 3 numbers, got shape {K.shape}")
        return K
    return None


class FolderBackgrounds:
    """RGB + depth image pairs in a folder.

    Naming, either or both of:

    - flat, YCB-Video style: ``<root>/<name>-color.png`` (or ``.jpg``) with ``<root>/<name>-depth.png``
      (or ``-depth.npy``);
    - split: ``<root>/rgb/<name>.png`` (or ``.jpg``) with ``<root>/depth/<name>.png`` (or ``.npy``).

    Depth ``.png``: single-channel uint16, metres = value / ``depth_scale`` (default 1000, i.e. millimetres;
    YCB-Video uses 10000); depth ``.npy``: (H, W) float metres. 0, NaN and negative mean missing.
    Intrinsics: ``K`` if given, else ``<root>/intrinsics.json`` (``{"K": [[...]]}`` or
    ``{"fx", "fy", "cx", "cy"}``), else ``<root>/K.txt`` (3 x 3 numbers). Frames are ordered by name.
    """

    def __init__(self, root: Path, depth_scale: float = 1000.0, K: np.ndarray | None = None) -> None:
        self.root = Path(root).expanduser()
        if not self.root.is_dir():
            raise BackgroundError(f"{self.root}: background folder does not exist")
        if not (isinstance(depth_scale, (int, float)) and math.isfinite(depth_scale) and depth_scale > 0):
            raise BackgroundError(f"backgrounds.depth_scale: must be a positive number, got {depth_scale!r}")
        self.depth_scale = float(depth_scale)
        self.name = f"folder:{self.root}"
        self.pairs = self._discover()
        K = _read_intrinsics(self.root) if K is None else K
        if K is None:
            raise BackgroundError(f"{self.root}: no intrinsics; add intrinsics.json or K.txt, or pass K")
        self.K = np.asarray(K, dtype=np.float64)
        if self.K.shape != (3, 3):
            raise BackgroundError(f"{self.root}: K must be 3x3, got shape {self.K.shape}")

    def _discover(self) -> list[tuple[str, Path, Path]]:
        pairs: dict[str, tuple[Path, Path]] = {}

        def depth_for(stem_path: Path) -> Path | None:
            return next((stem_path.with_name(stem_path.name + s) for s in (".png", ".npy")
                         if stem_path.with_name(stem_path.name + s).is_file()), None)

        def add(name: str, rgb: Path, depth: Path | None) -> None:
            if depth is None:
                raise BackgroundError(f"{rgb}: colour image without a depth image (expected next to it: see naming)")
            if name in pairs:
                raise BackgroundError(f"{rgb}: frame name {name!r} also used by {pairs[name][0]}")
            pairs[name] = (rgb, depth)

        for p in sorted(self.root.iterdir()):
            m = re.match(r"^(.+)-color$", p.stem)
            if p.is_file() and m and p.suffix.lower() in IMAGE_SUFFIXES:
                add(m.group(1), p, depth_for(p.with_name(m.group(1) + "-depth")))
        rgb_dir, depth_dir = self.root / "rgb", self.root / "depth"
        if rgb_dir.is_dir():
            for p in sorted(rgb_dir.iterdir()):
                if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES:
                    add(p.stem, p, depth_for(depth_dir / p.stem))
        if not pairs:
            raise BackgroundError(
                f"{self.root}: no RGB-D pairs found (expected <name>-color.png + <name>-depth.png, "
                "or rgb/<name>.png + depth/<name>.png)"
            )
        return [(n, *pairs[n]) for n in sorted(pairs)]

    def __len__(self) -> int:
        return len(self.pairs)

    def _read_depth(self, path: Path) -> np.ndarray:
        if path.suffix == ".npy":
            try:
                d = np.load(path, allow_pickle=False)
            except (OSError, ValueError) as e:
                raise BackgroundError(f"{path}: cannot read depth array ({e})") from e
            if d.ndim != 2 or d.dtype.kind != "f":
                raise BackgroundError(f"{path}: depth .npy must be (H, W) float metres, got {d.shape} {d.dtype}")
            return _clean_depth(d)
        d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if d is None:
            raise BackgroundError(f"{path}: cannot read depth image")
        if d.ndim != 2 or d.dtype != np.uint16:
            raise BackgroundError(
                f"{path}: depth PNG must be single-channel uint16 (value / depth_scale = metres), "
                f"got {d.shape} {d.dtype}"
            )
        return (d.astype(np.float32) / np.float32(self.depth_scale)).astype(np.float32)

    def get(self, i: int) -> Background:
        """Frame ``i`` in name order, with the folder's intrinsics."""
        name, rgb_path, depth_path = self.pairs[frame_index(i, len(self.pairs), self.name)]
        bgr = cv2.imread(str(rgb_path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise BackgroundError(f"{rgb_path}: cannot read colour image")
        depth = self._read_depth(depth_path)
        if depth.shape != bgr.shape[:2]:
            raise BackgroundError(
                f"{depth_path}: depth is {depth.shape[1]}x{depth.shape[0]} but {rgb_path.name} is "
                f"{bgr.shape[1]}x{bgr.shape[0]} (W x H)"
            )
        K = checked_K(self.K, bgr.shape[1], bgr.shape[0], f"{self.root}: K")
        return Background(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), depth, K.copy(), name)


# ------------------------------------------------------------------------------------ old location
