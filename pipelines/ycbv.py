"""Reader for the YCB-Video dataset (PoseCNN, Xiang et al. 2017) in its released layout.

Layout (see ``/work/shared/REFERENCE.md``)::

    ROOT/data/<seq:04d>/<frame:06d>-color.png   RGB uint8 (480, 640, 3)
                        <frame:06d>-depth.png   uint16 (480, 640); metres = value / factor_depth, 0 = missing
                        <frame:06d>-label.png   uint8 (480, 640); class index, 0 = background
                        <frame:06d>-meta.mat    MATLAB v5 (fields below)
                        <frame:06d>-box.txt     lines "<class_name> x1 y1 x2 y2" (floats, pixels)
    ROOT/image_sets/{train,val,keyframe}.txt    lines "0048/000001"
    ROOT/classes.txt                            21 names; index = line number (1..21)
    ROOT/models/<class>/textured.obj            metres

Meta fields: ``cls_indexes`` (N, 1) uint8; ``factor_depth`` (1, 1); ``intrinsic_matrix`` (3, 3) float64;
``poses`` (3, 4, N) float64 object-to-camera ``[R|t]`` in metres, (3, 4) when N = 1; ``center`` (N, 2) pixels;
``rotation_translation_matrix`` (3, 4) world-to-camera; ``vertmap`` (480, 640, 3) float32.

Every error names the file and, for meta files, the field. Camera conventions come from
:mod:`xsection_toolkit.dataset_spec.camera` (OpenCV axes, pixel centres at integer coordinates).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from xsection_toolkit.dataset_spec.camera import (
    YCBV_K_0000_0059,
    YCBV_K_0060_ON,
    CameraError,
    check_intrinsics,
    check_pose,
    invert_rigid,
)

IMAGE_WIDTH = 640
IMAGE_HEIGHT = 480

#: The 21 YCB-Video classes in ``classes.txt`` order; class index = position + 1.
YCBV_CLASSES: tuple[str, ...] = (
    "002_master_chef_can", "003_cracker_box", "004_sugar_box", "005_tomato_soup_can", "006_mustard_bottle",
    "007_tuna_fish_can", "008_pudding_box", "009_gelatin_box", "010_potted_meat_can", "011_banana",
    "019_pitcher_base", "021_bleach_cleanser", "024_bowl", "025_mug", "035_power_drill", "036_wood_block",
    "037_scissors", "040_large_marker", "051_large_clamp", "052_extra_large_clamp", "061_foam_brick",
)

#: Videos 0048-0059 hold the keyframe test set; the paper held them out for validation and fine-tuned on
#: the other 80 videos, 100 frames each.
VALIDATION_VIDEOS: tuple[int, ...] = tuple(range(48, 60))
PAPER_FRAMES_PER_VIDEO = 100

#: The camera changed at video 0060 (see ``xsection_toolkit.dataset_spec.camera.YCBV_K_0000_0059`` / ``YCBV_K_0060_ON``).
CAMERA_CHANGE_VIDEO = 60

_META_FIELDS = ("cls_indexes", "factor_depth", "intrinsic_matrix", "poses", "center", "rotation_translation_matrix")


class YCBVideoError(ValueError):
    """A YCB-Video file is missing or malformed; the message names the file (and the field)."""


def is_validation_video(seq: int) -> bool:
    """True for the 12 videos 0048-0059 that the paper held out (the keyframe test set)."""
    return int(seq) in VALIDATION_VIDEOS


def default_intrinsics(seq: int) -> np.ndarray:
    """(3, 3) float64 nominal K for video ``seq``; only a fallback, each meta file's own K is preferred."""
    return np.array(YCBV_K_0060_ON if int(seq) >= CAMERA_CHANGE_VIDEO else YCBV_K_0000_0059, dtype=np.float64)


@dataclass
class YCBVObject:
    """One annotated object of a frame.

    ``class_index``: 1-based index into ``classes.txt``; ``class_name``: its name;
    ``camera_from_object``: (4, 4) float64 rigid transform, metres (object frame -> OpenCV camera frame);
    ``center``: (2,) float64 projected model origin ``(u, v)`` in pixels, from the meta file;
    ``box``: (4,) float64 ``x1, y1, x2, y2`` in pixels from ``-box.txt``, or None when absent.
    """

    class_index: int
    class_name: str
    camera_from_object: np.ndarray
    center: np.ndarray
    box: np.ndarray | None = None


@dataclass
class YCBVFrame:
    """One YCB-Video frame.

    ``rgb``: (480, 640, 3) uint8; ``depth_m``: (480, 640) float32 metres (planar z), 0 = missing;
    ``label``: (480, 640) uint8 class index, 0 = background; ``K``: (3, 3) float64 from the meta file;
    ``objects``: annotated objects in meta order; ``world_from_camera``: (4, 4) float64, the inverse of the
    meta's world-to-camera ``rotation_translation_matrix``; ``factor_depth``: depth PNG units per metre;
    ``vertmap``: (480, 640, 3) float32 object coordinates in metres, only when asked for, else None.
    """

    seq: int
    frame: int
    rgb: np.ndarray
    depth_m: np.ndarray
    label: np.ndarray
    K: np.ndarray
    objects: list[YCBVObject]
    world_from_camera: np.ndarray
    factor_depth: float
    vertmap: np.ndarray | None = None

    def world_from_object(self, i: int) -> np.ndarray:
        """(4, 4) float64 pose of object ``i`` in the video's world frame (how the authors' voxeliser placed it)."""
        return self.world_from_camera @ self.objects[i].camera_from_object


# ----------------------------------------------------------------------------------------------- small readers


def _require_file(path: Path, what: str) -> Path:
    if not path.is_file():
        raise YCBVideoError(f"{path}: missing {what}")
    return path


def read_classes(path: Path) -> list[str]:
    """Class names of ``classes.txt``, in file order (line 1 is class index 1)."""
    _require_file(path, "class list (classes.txt)")
    names = [line.strip() for line in path.read_text().splitlines() if line.strip()]
    if not names:
        raise YCBVideoError(f"{path}: no class names")
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise YCBVideoError(f"{path}: duplicate class names {duplicates}")
    return names


_IMAGE_SET_LINE = re.compile(r"^(\d{4})/(\d{6})$")


def read_image_set(path: Path) -> list[tuple[int, int]]:
    """``(seq, frame)`` pairs of an image-set file, in file order."""
    _require_file(path, "image set")
    out = []
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line:
            continue
        m = _IMAGE_SET_LINE.match(line)
        if not m:
            raise YCBVideoError(f"{path}:{lineno}: expected a line like '0048/000001', got {line!r}")
        out.append((int(m.group(1)), int(m.group(2))))
    return out


def read_boxes(path: Path, classes: Sequence[str]) -> dict[str, np.ndarray]:
    """``-box.txt`` as ``{class_name: (4,) float64 [x1, y1, x2, y2] pixels}``."""
    boxes: dict[str, np.ndarray] = {}
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 5:
            raise YCBVideoError(f"{path}:{lineno}: expected '<class_name> x1 y1 x2 y2', got {line!r}")
        name = parts[0]
        if name not in classes:
            raise YCBVideoError(f"{path}:{lineno}: unknown class name {name!r}")
        try:
            box = np.array([float(v) for v in parts[1:]], dtype=np.float64)
        except ValueError:
            raise YCBVideoError(f"{path}:{lineno}: box coordinates are not numbers: {line!r}") from None
        boxes[name] = box
    return boxes


def _imread(path: Path, what: str) -> np.ndarray:
    import cv2

    _require_file(path, what)
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise YCBVideoError(f"{path}: cannot decode {what} as an image")
    return img


def _check_size(img: np.ndarray, path: Path, what: str) -> None:
    if img.shape[:2] != (IMAGE_HEIGHT, IMAGE_WIDTH):
        raise YCBVideoError(
            f"{path}: {what} must be {IMAGE_WIDTH}x{IMAGE_HEIGHT}, got {img.shape[1]}x{img.shape[0]} (shape {img.shape})"
        )


def read_color(path: Path) -> np.ndarray:
    """(480, 640, 3) uint8 RGB (an alpha channel, if any, is dropped)."""
    import cv2

    img = _imread(path, "colour image")
    _check_size(img, path, "colour image")
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] not in (3, 4):
        raise YCBVideoError(f"{path}: colour image must be 8-bit RGB(A), got dtype {img.dtype} shape {img.shape}")
    return cv2.cvtColor(img[:, :, :3], cv2.COLOR_BGR2RGB)  # OpenCV decodes to BGR


def read_depth(path: Path, factor_depth: float) -> np.ndarray:
    """(480, 640) float32 planar depth in metres (PNG value / ``factor_depth``), 0 = missing."""
    img = _imread(path, "depth image")
    _check_size(img, path, "depth image")
    if img.dtype != np.uint16 or img.ndim != 2:
        raise YCBVideoError(f"{path}: depth image must be single-channel uint16, got dtype {img.dtype} shape {img.shape}")
    return (img.astype(np.float64) / factor_depth).astype(np.float32)


def read_label(path: Path, n_classes: int) -> np.ndarray:
    """(480, 640) uint8 class index per pixel, 0 = background."""
    img = _imread(path, "label image")
    _check_size(img, path, "label image")
    if img.dtype != np.uint8 or img.ndim != 2:
        raise YCBVideoError(f"{path}: label image must be single-channel uint8, got dtype {img.dtype} shape {img.shape}")
    top = int(img.max())
    if top > n_classes:
        raise YCBVideoError(f"{path}: label value {top} is not a class index (classes.txt has {n_classes})")
    return img


# ----------------------------------------------------------------------------------------------- meta files


def _field(meta: dict, path: Path, name: str) -> np.ndarray:
    if name not in meta:
        raise YCBVideoError(f"{path}: field '{name}' is missing")
    return np.asarray(meta[name])


def _shape_error(path: Path, name: str, expected: str, arr: np.ndarray) -> YCBVideoError:
    return YCBVideoError(f"{path}: field '{name}': expected shape {expected}, got {arr.shape} ({arr.dtype})")


def _as_float(arr: np.ndarray, path: Path, name: str) -> np.ndarray:
    try:
        out = arr.astype(np.float64)
    except (TypeError, ValueError):
        raise YCBVideoError(f"{path}: field '{name}': not numeric (dtype {arr.dtype})") from None
    if not np.all(np.isfinite(out)):
        raise YCBVideoError(f"{path}: field '{name}': contains NaN or infinity")
    return out


def _rigid(Rt: np.ndarray) -> np.ndarray:
    """(3, 4) ``[R|t]`` -> (4, 4) homogeneous transform."""
    T = np.eye(4)
    T[:3, :4] = Rt
    return T


def parse_meta(meta: dict, path: Path, n_classes: int) -> dict:
    """Validate the fields of a loaded ``-meta.mat`` and return them in canonical shapes.

    Returns a dict with ``cls_indexes`` (N,) int64 1-based, ``factor_depth`` float, ``K`` (3, 3) float64,
    ``camera_from_object`` (N, 4, 4) float64 metres, ``center`` (N, 2) float64 pixels and
    ``world_from_camera`` (4, 4) float64.
    """
    cls = _field(meta, path, "cls_indexes")
    if cls.ndim > 2 or (cls.ndim == 2 and 1 not in cls.shape):
        raise _shape_error(path, "cls_indexes", "(N, 1)", cls)
    cls = _as_float(cls, path, "cls_indexes").reshape(-1)
    if np.any(cls != np.round(cls)):
        raise YCBVideoError(f"{path}: field 'cls_indexes': not integers: {cls.tolist()}")
    cls = cls.astype(np.int64)
    bad = [int(c) for c in cls if not 1 <= c <= n_classes]
    if bad:
        raise YCBVideoError(f"{path}: field 'cls_indexes': unknown class index {bad} (classes.txt has {n_classes})")
    n = len(cls)

    factor = _as_float(_field(meta, path, "factor_depth"), path, "factor_depth")
    if factor.size != 1 or not factor.reshape(-1)[0] > 0:
        raise YCBVideoError(f"{path}: field 'factor_depth': expected one positive number, got {factor.tolist()}")

    K = _field(meta, path, "intrinsic_matrix")
    if K.shape != (3, 3):
        raise _shape_error(path, "intrinsic_matrix", "(3, 3)", K)
    K = _as_float(K, path, "intrinsic_matrix")
    try:
        check_intrinsics(K, IMAGE_WIDTH, IMAGE_HEIGHT, where=f"{path}: field 'intrinsic_matrix'")
    except CameraError as e:
        raise YCBVideoError(str(e)) from None

    poses = _field(meta, path, "poses")
    # MATLAB drops a trailing singleton axis, so a one-object frame stores (3, 4) instead of (3, 4, 1).
    if poses.shape == (3, 4):
        poses = poses[:, :, None]
    if poses.ndim != 3 or poses.shape[:2] != (3, 4):
        raise _shape_error(path, "poses", "(3, 4, N) or (3, 4)", poses)
    if poses.shape[2] != n:
        raise YCBVideoError(
            f"{path}: field 'cls_indexes' has {n} entries but field 'poses' has {poses.shape[2]} (shape {poses.shape})"
        )
    poses = _as_float(poses, path, "poses")
    camera_from_object = np.stack(
        [check_pose(_rigid(poses[:, :, i]), f"{path}: field 'poses'[:, :, {i}]") for i in range(n)]
    ) if n else np.zeros((0, 4, 4))

    center = _field(meta, path, "center")
    if center.size == 2 * n and center.ndim <= 2 and (center.ndim < 2 or center.shape[-1] == 2):
        center = center.reshape(n, 2)
    else:
        raise _shape_error(path, "center", f"({n}, 2)", center)
    center = _as_float(center, path, "center")

    Rt = _field(meta, path, "rotation_translation_matrix")
    if Rt.shape != (3, 4):
        raise _shape_error(path, "rotation_translation_matrix", "(3, 4)", Rt)
    world_from_camera = invert_rigid(
        _rigid(_as_float(Rt, path, "rotation_translation_matrix")), f"{path}: field 'rotation_translation_matrix'"
    )
    return {
        "cls_indexes": cls,
        "factor_depth": float(factor.reshape(-1)[0]),
        "K": K,
        "camera_from_object": camera_from_object,
        "center": center,
        "world_from_camera": world_from_camera,
    }


def load_meta(path: Path, n_classes: int, *, with_vertmap: bool = False) -> dict:
    """Load and validate one ``-meta.mat`` (see :func:`parse_meta`); adds ``vertmap`` (480, 640, 3) float32 if asked."""
    import scipy.io

    _require_file(path, "meta file")
    names = list(_META_FIELDS) + (["vertmap"] if with_vertmap else [])
    try:
        # Loading only the named fields skips decompressing the large vertmap.
        meta = scipy.io.loadmat(str(path), variable_names=names)
    except NotImplementedError:
        raise YCBVideoError(f"{path}: not a MATLAB v5 file (v7.3/HDF5 is not the YCB-Video format)") from None
    except Exception as e:  # scipy raises several types for corrupt files
        raise YCBVideoError(f"{path}: cannot read MATLAB file: {e}") from None
    out = parse_meta(meta, path, n_classes)
    if with_vertmap:
        vm = _field(meta, path, "vertmap")
        if vm.shape != (IMAGE_HEIGHT, IMAGE_WIDTH, 3):
            raise _shape_error(path, "vertmap", f"({IMAGE_HEIGHT}, {IMAGE_WIDTH}, 3)", vm)
        out["vertmap"] = vm.astype(np.float32)
    return out


# ----------------------------------------------------------------------------------------------- the dataset


def even_spread(items: Sequence, n: int) -> list:
    """``n`` items spread evenly over ``items`` (first and last included), all of them when ``n >= len``."""
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    if n >= len(items):
        return list(items)
    if n == 0:
        return []
    if n == 1:
        return [items[len(items) // 2]]
    idx = np.round(np.linspace(0, len(items) - 1, n)).astype(int)
    return [items[i] for i in idx]


class YCBVideo:
    """A YCB-Video root folder. Nothing is read until asked for, except ``classes.txt``."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise YCBVideoError(f"{self.root}: YCB-Video root folder does not exist")
        #: Class names; ``classes[i - 1]`` is class index ``i``.
        self.classes: list[str] = read_classes(self.root / "classes.txt")
        self._frames: dict[int, list[int]] = {}
        self._image_sets: dict[str, list[tuple[int, int]]] = {}

    # -- naming

    def class_name(self, class_index: int) -> str:
        """Name of 1-based ``class_index``."""
        if not 1 <= int(class_index) <= len(self.classes):
            raise YCBVideoError(
                f"{self.root / 'classes.txt'}: unknown class index {class_index} (valid 1..{len(self.classes)})"
            )
        return self.classes[int(class_index) - 1]

    def class_index(self, class_name: str) -> int:
        """1-based index of ``class_name``."""
        if class_name not in self.classes:
            raise YCBVideoError(f"{self.root / 'classes.txt'}: unknown class name {class_name!r}")
        return self.classes.index(class_name) + 1

    def frame_path(self, seq: int, frame: int, suffix: str) -> Path:
        """Path of ``data/<seq:04d>/<frame:06d>-<suffix>``, e.g. suffix ``"meta.mat"``."""
        return self.root / "data" / f"{int(seq):04d}" / f"{int(frame):06d}-{suffix}"

    def model_path(self, class_name: str) -> Path:
        """``models/<class>/textured.obj``; raises if the class is unknown or the file is missing."""
        if class_name not in self.classes:
            raise YCBVideoError(f"{self.root / 'classes.txt'}: unknown class name {class_name!r}")
        return _require_file(self.root / "models" / class_name / "textured.obj", f"model of class {class_name!r}")

    def load_model(self, class_name: str):
        """The class's model as a ``trimesh.Trimesh`` in metres (object frame)."""
        import trimesh

        path = self.model_path(class_name)
        try:
            return trimesh.load(str(path), force="mesh")
        except Exception as e:
            raise YCBVideoError(f"{path}: cannot load model of class {class_name!r}: {e}") from None

    # -- listing

    def sequences(self) -> list[int]:
        """Sorted video numbers found under ``data/`` (folders named with 4 digits)."""
        data = self.root / "data"
        if not data.is_dir():
            raise YCBVideoError(f"{data}: missing data folder")
        return sorted(int(p.name) for p in data.iterdir() if p.is_dir() and re.fullmatch(r"\d{4}", p.name))

    def frames(self, seq: int) -> list[int]:
        """Sorted frame numbers of video ``seq`` (from its ``-color.png`` files)."""
        seq = int(seq)
        if seq not in self._frames:
            folder = self.root / "data" / f"{seq:04d}"
            if not folder.is_dir():
                raise YCBVideoError(f"{folder}: missing video folder")
            names = (re.fullmatch(r"(\d{6})-color\.png", p.name) for p in folder.iterdir())
            self._frames[seq] = sorted(int(m.group(1)) for m in names if m)
        return list(self._frames[seq])

    def image_set(self, name: str) -> list[tuple[int, int]]:
        """``(seq, frame)`` pairs of ``image_sets/<name>.txt`` (``train``, ``val``, ``keyframe``)."""
        if name not in self._image_sets:
            self._image_sets[name] = read_image_set(self.root / "image_sets" / f"{name}.txt")
        return list(self._image_sets[name])

    def train_sequences(self) -> list[int]:
        """Videos present under ``data/`` that the paper trained on (all but 0048-0059)."""
        return [s for s in self.sequences() if not is_validation_video(s)]

    def validation_sequences(self) -> list[int]:
        """Videos present under ``data/`` that the paper held out (0048-0059)."""
        return [s for s in self.sequences() if is_validation_video(s)]

    def select_frames(
        self, seq: int, n: int = PAPER_FRAMES_PER_VIDEO, mode: str = "even", image_set: str | None = None
    ) -> list[int]:
        """``n`` frames of video ``seq`` spread evenly over the video.

        ``mode="even"`` spreads over every frame on disk; ``mode="image_set"`` spreads over the frames of
        ``seq`` listed in ``image_sets/<image_set>.txt``. Frames are returned sorted.
        """
        if mode == "even":
            pool = self.frames(seq)
        elif mode == "image_set":
            if image_set is None:
                raise ValueError("select_frames(mode='image_set') needs image_set='train'|'val'|'keyframe'")
            pool = sorted({f for s, f in self.image_set(image_set) if s == int(seq)})
        else:
            raise ValueError(f"select_frames: mode must be 'even' or 'image_set', got {mode!r}")
        return even_spread(pool, n)

    # -- frames

    def read_meta(self, seq: int, frame: int, *, with_vertmap: bool = False) -> dict:
        """Validated meta fields of one frame (see :func:`parse_meta`)."""
        return load_meta(self.frame_path(seq, frame, "meta.mat"), len(self.classes), with_vertmap=with_vertmap)

    def read_frame(self, seq: int, frame: int, *, with_vertmap: bool = False) -> YCBVFrame:
        """Read and validate every file of one frame; see :class:`YCBVFrame` for shapes and units."""
        meta = self.read_meta(seq, frame, with_vertmap=with_vertmap)
        box_path = self.frame_path(seq, frame, "box.txt")
        boxes = read_boxes(box_path, self.classes) if box_path.is_file() else {}
        objects = [
            YCBVObject(
                class_index=int(c),
                class_name=self.classes[int(c) - 1],
                camera_from_object=meta["camera_from_object"][i],
                center=meta["center"][i],
                box=boxes.get(self.classes[int(c) - 1]),
            )
            for i, c in enumerate(meta["cls_indexes"])
        ]
        return YCBVFrame(
            seq=int(seq),
            frame=int(frame),
            rgb=read_color(self.frame_path(seq, frame, "color.png")),
            depth_m=read_depth(self.frame_path(seq, frame, "depth.png"), meta["factor_depth"]),
            label=read_label(self.frame_path(seq, frame, "label.png"), len(self.classes)),
            K=meta["K"],
            objects=objects,
            world_from_camera=meta["world_from_camera"],
            factor_depth=meta["factor_depth"],
            vertmap=meta.get("vertmap"),
        )

    def iter_frames(self, pairs: Iterable[tuple[int, int]], **kw) -> Iterable[YCBVFrame]:
        """Read each ``(seq, frame)`` of ``pairs`` in turn."""
        for seq, frame in pairs:
            yield self.read_frame(seq, frame, **kw)
