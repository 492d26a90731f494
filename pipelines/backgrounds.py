"""RGB-D background sources: NYU Depth v2 (labeled .mat), folders of image pairs, procedural rooms.

Every source is a :class:`BackgroundSource`: ``len(source)`` frames, ``source.get(i)`` returns a
:class:`Background`. Cameras follow :mod:`xsection_toolkit.dataset_spec.camera` (OpenCV axes, pixel centres at integer
coordinates, planar depth in metres with 0 = missing).
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import cv2
import h5py
import numpy as np

from xsection_toolkit.dataset_spec.camera import NYU_K, check_intrinsics, look_at, pixel_rays, CameraError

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
        return int(self.rgb.shape[1])

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])


@runtime_checkable
class BackgroundSource(Protocol):
    """Indexed RGB-D frames: ``len(src)``, ``src.name`` and ``src.get(i)`` for ``0 <= i < len(src)``."""

    name: str

    def __len__(self) -> int: ...

    def get(self, i: int) -> Background: ...


def _index(i: int, n: int, name: str) -> int:
    if not isinstance(i, (int, np.integer)) or not 0 <= i < n:
        raise IndexError(f"{name}: frame index {i!r} out of range [0, {n})")
    return int(i)


def _clean_depth(depth: np.ndarray) -> np.ndarray:
    """(H, W) float32 metres with NaN, infinite and negative values set to 0 (missing)."""
    d = np.asarray(depth, dtype=np.float32)
    return np.where(np.isfinite(d) & (d > 0), d, np.float32(0)).astype(np.float32)


def _as_K(K, width: int, height: int, where: str) -> np.ndarray:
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
        self.K = _as_K(NYU_K if K is None else K, self.width, self.height, f"{self.path}: K")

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
        i = _index(i, self._n, self.name)
        f = self._handle()
        try:
            rgb = np.ascontiguousarray(f["images"][i].transpose(2, 1, 0))
            depth = _clean_depth(f[self.depth_key][i].T)
        except (OSError, KeyError) as e:
            raise BackgroundError(f"{self.path}: cannot read frame {i} of 'images'/'{self.depth_key}': {e}") from e
        return Background(rgb, np.ascontiguousarray(depth), self.K.copy(), f"nyu/{i:04d}")

    def close(self) -> None:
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
        name, rgb_path, depth_path = self.pairs[_index(i, len(self.pairs), self.name)]
        bgr = cv2.imread(str(rgb_path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise BackgroundError(f"{rgb_path}: cannot read colour image")
        depth = self._read_depth(depth_path)
        if depth.shape != bgr.shape[:2]:
            raise BackgroundError(
                f"{depth_path}: depth is {depth.shape[1]}x{depth.shape[0]} but {rgb_path.name} is "
                f"{bgr.shape[1]}x{bgr.shape[0]} (W x H)"
            )
        K = _as_K(self.K, bgr.shape[1], bgr.shape[0], f"{self.root}: K")
        return Background(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), depth, K.copy(), name)


# ------------------------------------------------------------------------------------- procedural

# Room faces are surfaces 0-5: 2 * axis + (0 for the low side, 1 for the high side); boxes follow from 6.
FLOOR, CEILING = 4, 5
FIRST_BOX = 6


@dataclass(frozen=True)
class RoomScene:
    """The analytic scene behind one procedural frame (world frame: z up, floor at z = 0).

    Attributes
    ----------
    world_from_camera : (4, 4) float64, OpenCV camera axes
    room_hi : (3,) float64, the room is the box [0, room_hi] seen from inside, metres
    boxes : (B, 2, 3) float64, axis-aligned solid boxes (lo, hi) in metres: table top, legs, furniture, clutter
    materials : list of dict, one per surface id (6 room faces, then one per box)
    light_dir : (3,) float64, unit direction towards the light
    """

    world_from_camera: np.ndarray
    room_hi: np.ndarray
    boxes: np.ndarray
    materials: list = field(repr=False)
    light_dir: np.ndarray = field(repr=False)


def _nyu_like_K(width: int, height: int) -> np.ndarray:
    """NYU_K rescaled per axis to ``width`` x ``height``, keeping pixel centres on integer coordinates."""
    K = np.array(NYU_K, dtype=np.float64)
    sx, sy = width / NYU_WIDTH, height / NYU_HEIGHT
    K[0, 0] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K


_WALL_COLOURS = [(225, 220, 205), (200, 205, 210), (215, 200, 170), (180, 195, 175), (235, 235, 230), (190, 170, 160)]
_FLOOR_COLOURS = [(150, 110, 75), (120, 120, 125), (175, 150, 115), (95, 80, 70), (200, 195, 185)]
_WOOD_COLOURS = [(140, 95, 60), (180, 140, 95), (90, 60, 40), (200, 190, 175)]


class ProceduralBackgrounds:
    """Room-like RGB-D frames computed analytically: the embedded default background source.

    Frame ``i`` is a pure function of ``(seed, i)``: a room (floor, walls, ceiling) with a table, furniture
    against the walls and clutter on the table, all axis-aligned boxes, ray-cast exactly with numpy
    (planar depth in metres, mostly 1-4 m, up to the far corners of a room of at most 6 x 5 x 3 m),
    textured procedurally and Lambert-shaded.

    With ``holes`` (like NYU ``rawDepths``; without, like the in-painted ``depths``) depth goes missing
    as on a structured-light sensor: outside 0.5-5 m, in the projector's shadow left of near edges, at
    depth discontinuities, and in a few random blobs.

    Parameters
    ----------
    count : int, number of frames
    width, height : int, image size in pixels
    K : (3, 3) float64 or None; default ``NYU_K``, rescaled per axis when the size is not 640 x 480
    seed : int >= 0
    holes : bool
    """

    MIN_RANGE_M, MAX_RANGE_M = 0.5, 5.0
    BASELINE_M = 0.075  # projector-camera baseline of a Kinect-like sensor

    def __init__(self, count: int, width: int = NYU_WIDTH, height: int = NYU_HEIGHT,
                 K: np.ndarray | None = None, seed: int = 0, holes: bool = True) -> None:
        if not isinstance(count, (int, np.integer)) or count < 1:
            raise BackgroundError(f"backgrounds.count: must be a positive integer, got {count!r}")
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise BackgroundError(f"backgrounds.seed: must be a non-negative integer, got {seed!r}")
        for key, v in (("width", width), ("height", height)):
            if not isinstance(v, (int, np.integer)) or v < 8:
                raise BackgroundError(f"backgrounds.{key}: must be an integer >= 8, got {v!r}")
        self.count, self.width, self.height = int(count), int(width), int(height)
        self.seed, self.holes = int(seed), bool(holes)
        self.K = _as_K(_nyu_like_K(width, height) if K is None else K, width, height, "backgrounds.K")
        self.name = f"procedural:seed={seed}:{width}x{height}"
        self._rays_t = np.ascontiguousarray(pixel_rays(self.K, self.width, self.height).reshape(-1, 3).T, np.float32)

    def __len__(self) -> int:
        return self.count

    def _rng(self, i: int, stream: int) -> np.random.Generator:
        # Independent streams for layout, texture and holes, so toggling holes leaves the image unchanged.
        return np.random.default_rng([self.seed, i, stream])

    # ---- scene

    def scene(self, i: int) -> RoomScene:
        """The analytic scene of frame ``i``."""
        i = _index(i, self.count, self.name)
        rng = self._rng(i, 0)
        room = np.array([rng.uniform(3.5, 6.0), rng.uniform(3.0, 5.0), rng.uniform(2.5, 3.0)])
        boxes, kinds = [], []

        table_c = np.array([room[0] * rng.uniform(0.4, 0.65), room[1] * rng.uniform(0.35, 0.65)])
        t_half = np.array([rng.uniform(0.4, 0.8), rng.uniform(0.3, 0.5)])
        t_h, top = rng.uniform(0.70, 0.78), 0.04
        boxes.append([[*(table_c - t_half), t_h - top], [*(table_c + t_half), t_h]])
        kinds.append("table")
        for sx in (-1, 1):
            for sy in (-1, 1):
                c = table_c + np.array([sx, sy]) * (t_half - 0.06)
                boxes.append([[*(c - 0.025), 0.0], [*(c + 0.025), t_h - top]])
                kinds.append("table")
        for _ in range(rng.integers(1, 5)):  # clutter on the table top
            half = rng.uniform([0.04, 0.04], [0.17, 0.17])
            c = table_c + rng.uniform(-1, 1, 2) * np.maximum(t_half - half, 0.0)
            boxes.append([[*(c - half), t_h], [*(c + half), t_h + rng.uniform(0.05, 0.35)]])
            kinds.append("clutter")

        # The camera looks at the table from 1.2-2.6 m away, inside the room with a margin.
        az = rng.uniform(0, 2 * np.pi)
        eye_xy = np.clip(table_c + rng.uniform(1.2, 2.6) * np.array([np.cos(az), np.sin(az)]), 0.3, room[:2] - 0.3)
        if np.linalg.norm(eye_xy - table_c) < np.linalg.norm(t_half) + 0.3:  # clamped onto the table: back off
            eye_xy = np.clip(table_c - (np.linalg.norm(t_half) + 0.5) * np.array([np.cos(az), np.sin(az)]),
                             0.3, room[:2] - 0.3)
        eye = np.array([*eye_xy, rng.uniform(1.1, 1.7)])
        if np.all(np.abs(eye_xy - table_c) < t_half + 0.2):  # still over the table (tiny room): look down on it
            eye[2] = 1.7
        target = np.array([*(table_c + rng.uniform(-0.3, 0.3, 2)), t_h + rng.uniform(-0.25, 0.15)])

        for _ in range(rng.integers(1, 4)):  # furniture against a wall, never around the camera
            size = rng.uniform([0.4, 0.3, 0.4], [1.2, 0.6, 1.9])
            wall = rng.integers(4)
            axis, along = wall // 2, 1 - wall // 2
            lo = np.zeros(3)
            hi = np.zeros(3)
            lo[axis] = 0.0 if wall % 2 == 0 else room[axis] - size[1]
            hi[axis] = lo[axis] + size[1]
            lo[along] = rng.uniform(0, max(room[along] - size[0], 0.01))
            hi[along] = lo[along] + size[0]
            hi[2] = size[2]
            if np.all(eye[:2] > lo[:2] - 0.3) and np.all(eye[:2] < hi[:2] + 0.3):
                continue
            boxes.append([lo, hi])
            kinds.append("furniture")

        materials = [self._material(rng, "wall") for _ in range(4)] + [self._material(rng, "floor"),
                                                                     self._material(rng, "ceiling")]
        table_mat = self._material(rng, "table")
        materials += [table_mat if k == "table" else self._material(rng, k) for k in kinds]
        light = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), 1.0])
        return RoomScene(look_at(eye, target), room, np.asarray(boxes, dtype=np.float64), materials,
                         light / np.linalg.norm(light))

    @staticmethod
    def _material(rng: np.random.Generator, kind: str) -> dict:
        if kind == "wall":
            return {"kind": "paint", "colour": _WALL_COLOURS[rng.integers(len(_WALL_COLOURS))], "scale": 1.5, "amp": 8}
        if kind == "ceiling":
            return {"kind": "paint", "colour": (238, 238, 235), "scale": 2.0, "amp": 4}
        if kind == "floor":
            return {"kind": ["tiles", "planks", "checker"][rng.integers(3)],
                    "colour": _FLOOR_COLOURS[rng.integers(len(_FLOOR_COLOURS))],
                    "tile": rng.uniform(0.25, 0.6), "scale": 0.3, "amp": 18}
        if kind == "table":
            return {"kind": "planks", "colour": _WOOD_COLOURS[rng.integers(len(_WOOD_COLOURS))],
                    "tile": rng.uniform(0.1, 0.2), "scale": 0.05, "amp": 14}
        if kind == "furniture":
            return {"kind": ["paint", "planks"][rng.integers(2)],
                    "colour": _WOOD_COLOURS[rng.integers(len(_WOOD_COLOURS))] if rng.random() < 0.6
                    else tuple(int(c) for c in rng.integers(60, 230, 3)),
                    "tile": rng.uniform(0.1, 0.3), "scale": 0.2, "amp": 12}
        return {"kind": ["paint", "stripes"][rng.integers(2)],
                "colour": tuple(int(c) for c in rng.integers(30, 250, 3)),
                "tile": rng.uniform(0.02, 0.08), "scale": 0.05, "amp": 20}

    # ---- ray casting

    def render(self, i: int) -> dict:
        """Frame ``i`` before holes: ``rgb`` (H, W, 3) uint8, ``depth_m`` (H, W) float32 (every pixel > 0),
        ``surface`` (H, W) int32 surface id (0-5 room faces with :data:`FLOOR` = 4, then one per box), and
        the :class:`RoomScene` as ``scene``."""
        scene = self.scene(i)
        R = scene.world_from_camera[:3, :3].astype(np.float32)
        eye = scene.world_from_camera[:3, 3].astype(np.float32)
        # Structure of arrays, float32: per-axis (N,) rows vectorise well, and the depth error stays below
        # a micrometre at 5 m. d has unit camera-z, so the ray length t is the planar depth.
        d = R @ self._rays_t  # (3, N) world directions
        with np.errstate(divide="ignore"):
            inv = np.float32(1.0) / d  # +-inf where parallel to an axis, which the slab tests handle
        # Inside the room every ray leaves through one face: the nearest exit.
        room = scene.room_hi.astype(np.float32)
        t_exit = [np.where(d[k] > 0, (room[k] - eye[k]) * inv[k], -eye[k] * inv[k]) for k in range(3)]
        for k in range(3):
            t_exit[k][d[k] == 0] = np.inf
        depth = np.minimum(np.minimum(t_exit[0], t_exit[1]), t_exit[2])
        axis = np.where(t_exit[0] == depth, 0, np.where(t_exit[1] == depth, 1, 2)).astype(np.int32)
        d_axis = np.where(axis == 0, d[0], np.where(axis == 1, d[1], d[2]))
        surface = (2 * axis + (d_axis > 0)).astype(np.int32)
        for b, (lo, hi) in enumerate(scene.boxes.astype(np.float32)):
            idx = self._candidates(scene, lo, hi)
            if idx is None:
                continue
            t_near, t_far, ax = None, None, None
            for k in range(3):
                ik = inv[k, idx]
                with np.errstate(invalid="ignore"):  # 0 * inf on a slab plane: NaN, which never hits
                    t1, t2 = (lo[k] - eye[k]) * ik, (hi[k] - eye[k]) * ik
                tn, tf = np.minimum(t1, t2), np.maximum(t1, t2)
                if t_near is None:
                    t_near, t_far, ax = tn, tf, np.zeros(len(idx), np.int32)
                else:
                    ax = np.where(tn > t_near, k, ax)
                    t_near, t_far = np.maximum(t_near, tn), np.minimum(t_far, tf)
            hit = (t_near <= t_far) & (t_near > 1e-6) & (t_near < depth[idx])
            hit_idx = idx[hit]
            depth[hit_idx] = t_near[hit]
            axis[hit_idx] = ax[hit]
            surface[hit_idx] = FIRST_BOX + b
        n = d.shape[1]
        d_axis = np.where(axis == 0, d[0], np.where(axis == 1, d[1], d[2]))
        points = eye[:, None] + d * depth[None]  # (3, N)
        facing = np.where(d_axis > 0, np.float32(-1), np.float32(1))  # normal = facing * e_axis
        rgb = self._shade(scene, i, points, surface, axis, facing)
        H, W = self.height, self.width
        assert n == H * W
        return {
            "rgb": rgb.reshape(H, W, 3),
            "depth_m": depth.reshape(H, W).astype(np.float32),
            "surface": surface.reshape(H, W),
            "scene": scene,
        }

    def _candidates(self, scene: RoomScene, lo: np.ndarray, hi: np.ndarray) -> np.ndarray | None:
        """Flat pixel indices inside the box's projected bounding rectangle (all pixels if it straddles the camera)."""
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        T = scene.world_from_camera
        cam = (corners - T[:3, 3]) @ T[:3, :3]
        if np.all(cam[:, 2] <= 0):
            return None
        if np.any(cam[:, 2] < 1e-3):
            return np.arange(self.width * self.height)
        u = self.K[0, 0] * cam[:, 0] / cam[:, 2] + self.K[0, 2]
        v = self.K[1, 1] * cam[:, 1] / cam[:, 2] + self.K[1, 2]
        u0, u1 = max(int(np.floor(u.min())) - 1, 0), min(int(np.ceil(u.max())) + 1, self.width - 1)
        v0, v1 = max(int(np.floor(v.min())) - 1, 0), min(int(np.ceil(v.max())) + 1, self.height - 1)
        if u0 > u1 or v0 > v1:
            return None
        rows = np.arange(v0, v1 + 1)[:, None] * self.width
        return (rows + np.arange(u0, u1 + 1)[None]).reshape(-1)

    # ---- appearance

    def _shade(self, scene: RoomScene, i: int, points, surface, axis, facing) -> np.ndarray:
        """(N, 3) uint8 RGB from (3, N) world points: procedural albedo x (ambient + Lambert) + sensor noise."""
        rng = self._rng(i, 1)
        # Texture coordinates: the two world axes spanning each pixel's face.
        u = np.where(axis == 0, points[1], points[0])
        v = np.where(axis == 2, points[1], points[2])
        tone = np.empty(len(axis), np.float32)
        for sid in np.flatnonzero(np.bincount(surface)):
            idx = np.flatnonzero(surface == sid)
            tone[idx] = _tone(scene.materials[sid], u[idx], v[idx], np.random.default_rng([self.seed, i, 2, int(sid)]))
        lambert = np.clip(facing * scene.light_dir.astype(np.float32)[axis], 0.0, 1.0)
        # Light falls off from a lamp near the ceiling: brighter up close, darker in far corners.
        lamp = np.array([scene.room_hi[0] / 2, scene.room_hi[1] / 2, scene.room_hi[2] - 0.2], np.float32)
        r2 = (points[0] - lamp[0]) ** 2 + (points[1] - lamp[1]) ** 2 + (points[2] - lamp[2]) ** 2
        falloff = 1.0 / (1.0 + 0.04 * r2)
        tone *= (0.35 + 0.65 * lambert) * (0.55 + 0.6 * falloff) * np.float32(rng.uniform(0.85, 1.15))
        colours = np.array([m["colour"] for m in scene.materials], np.float32)
        rgb = colours[surface] * tone[:, None]
        rgb += (rng.standard_normal(len(axis), dtype=np.float32) * np.float32(2.0) + np.float32(0.5))[:, None]
        return np.clip(rgb, 0, 255).astype(np.uint8)

    # ---- holes

    def hole_mask(self, i: int, depth: np.ndarray) -> np.ndarray:
        """(H, W) bool, True where a structured-light sensor would report no depth for ``depth`` (H, W)."""
        rng = self._rng(i, 3)
        H, W = depth.shape
        mask = (depth < self.MIN_RANGE_M) | (depth > self.MAX_RANGE_M)
        # Projector shadow: background pixels just left of a nearer surface see the camera but not the
        # projector; the band is f * baseline * (1/z_near - 1/z_far) pixels wide.
        left, right = depth[:, :-1], depth[:, 1:]
        step = (left - right) > 0.03 * right
        width_px = np.where(step, self.K[0, 0] * self.BASELINE_M * (1 / right - 1 / np.maximum(left, 1e-6)), 0)
        width_px = np.ceil(width_px).astype(int)
        for k in range(int(width_px.max(initial=0))):
            shifted = np.zeros_like(mask)
            shifted[:, : W - 1 - k] = (width_px >= k + 1)[:, k:]
            mask |= shifted
        # Unreliable pixels along every discontinuity, with random dropout.
        jump = np.zeros_like(mask)
        dz_x = np.abs(np.diff(depth, axis=1)) > 0.03 * depth[:, 1:]
        dz_y = np.abs(np.diff(depth, axis=0)) > 0.03 * depth[1:, :]
        jump[:, 1:] |= dz_x
        jump[:, :-1] |= dz_x
        jump[1:, :] |= dz_y
        jump[:-1, :] |= dz_y
        jump = cv2.dilate(jump.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        mask |= jump & (rng.random((H, W)) < 0.6)
        # A few blobs (dark, shiny or grazing surfaces).
        blobs = np.zeros((H, W), np.uint8)
        scale = max(H, W) / 640.0
        for _ in range(rng.integers(1, 5)):
            centre = (int(rng.integers(0, W)), int(rng.integers(0, H)))
            axes = (max(1, int(rng.uniform(4, 30) * scale)), max(1, int(rng.uniform(3, 20) * scale)))
            cv2.ellipse(blobs, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        return mask | blobs.astype(bool)

    def get(self, i: int) -> Background:
        out = self.render(i)
        depth = out["depth_m"]
        if self.holes:
            depth = np.where(self.hole_mask(i, depth), np.float32(0), depth).astype(np.float32)
        return Background(out["rgb"], depth, self.K.copy(), f"procedural/{self.seed}/{i:06d}")


def _value_noise(uv: np.ndarray, rng: np.random.Generator, scale: float) -> np.ndarray:
    """(N,) float32 smooth noise in about [-1, 1] at world coordinates ``uv`` (N, 2) metres, feature size ``scale``."""
    lattice = rng.uniform(-1, 1, (64, 64)).astype(np.float32)
    g = uv * np.float32(1.0 / scale)
    # Bilinear lookup on a periodic lattice; cv2.remap does it in one C pass but wants maps under
    # 32767 rows, so the points are laid out in rows of 1024.
    n = len(g)
    rows = -(-n // 1024)
    maps = np.zeros((2, rows * 1024), np.float32)
    maps[:, :n] = g.T
    out = cv2.remap(lattice, maps[0].reshape(rows, 1024), maps[1].reshape(rows, 1024), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_WRAP)
    return out.reshape(-1)[:n]


def _tone(mat: dict, u: np.ndarray, v: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(N,) float32 brightness factor of material ``mat`` (its pattern and noise) at face coordinates ``u``, ``v``
    (N,) metres; the albedo is ``mat["colour"] * tone``."""
    uv = np.stack([u, v], axis=1)
    n = _value_noise(uv, rng, mat["scale"]) + 0.5 * _value_noise(uv, rng, mat["scale"] / 6)
    tone = 1.0 + np.float32(mat["amp"] / 255.0 * 3) * n
    kind = mat["kind"]
    if kind == "tiles":
        grout = (np.mod(u, mat["tile"]) < 0.012) | (np.mod(v, mat["tile"]) < 0.012)
        tone = np.where(grout, np.float32(0.55), tone)
    elif kind == "checker":
        parity = (np.floor(u / mat["tile"]) + np.floor(v / mat["tile"])) % 2
        tone = tone * np.where(parity > 0, np.float32(1.0), np.float32(0.7))
    elif kind == "planks":
        plank = np.floor(v / mat["tile"])
        shade = 0.85 + 0.3 * np.mod(plank * 0.618034, 1.0)  # per-plank brightness (golden-ratio hash)
        seam = np.mod(v, mat["tile"]) < 0.006
        tone = np.where(seam, np.float32(0.6), tone * shade)
    elif kind == "stripes":
        tone = tone * np.where(np.mod(u + v, 2 * mat["tile"]) < mat["tile"], np.float32(1.0), np.float32(0.6))
    return tone.astype(np.float32, copy=False)


# --------------------------------------------------------------------------------------- dispatch


_SPEC_FIELDS = {
    "procedural": {"count", "width", "height", "K", "seed", "holes"},
    "nyu": {"path", "depth_key", "K"},
    "folder": {"root", "depth_scale", "K"},
}


def load_background_source(spec: dict | str) -> BackgroundSource:
    """A background source from a spec.

    ``{"type": "procedural", "count": 1000, "width": 640, "height": 480, "K": None, "seed": 0, "holes": True}``,
    ``{"type": "nyu", "path": ".../nyu_depth_v2_labeled.mat", "depth_key": "depths"}`` or
    ``{"type": "folder", "root": ..., "depth_scale": 1000.0, "K": None}`` (only ``type`` and the path are
    required). A string is ``"procedural"`` (1000 frames), a ``.mat`` file or a folder.
    """
    if isinstance(spec, (str, os.PathLike)):
        s = str(spec)
        if s == "procedural":
            return ProceduralBackgrounds(1000)
        p = Path(s).expanduser()
        return NYUBackgrounds(p) if p.suffix.lower() == ".mat" else FolderBackgrounds(p)
    if not isinstance(spec, dict):
        raise BackgroundError(f"backgrounds: expected a mapping or a string, got {type(spec).__name__}")
    kind = spec.get("type")
    if kind not in _SPEC_FIELDS:
        raise BackgroundError(f"backgrounds.type: expected one of {sorted(_SPEC_FIELDS)}, got {kind!r}")
    extra = set(spec) - _SPEC_FIELDS[kind] - {"type"}
    if extra:
        raise BackgroundError(f"backgrounds: unknown field(s) {sorted(extra)} for type {kind!r}")
    args = {k: v for k, v in spec.items() if k != "type"}
    if kind == "procedural":
        args.setdefault("count", 1000)
        return ProceduralBackgrounds(**args)
    required = "path" if kind == "nyu" else "root"
    if required not in args:
        raise BackgroundError(f"backgrounds.{required}: required for type {kind!r}")
    if kind == "nyu":
        return NYUBackgrounds(Path(args.pop("path")), **args)
    return FolderBackgrounds(Path(args.pop("root")), **args)
