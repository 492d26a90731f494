"""RGB-D recordings as one frame type: TUM RGB-D folders, BOP scenes, Voxlets tabletop scenes and the toolkit's
own rendered sequences (YCB-Video videos are read in the pipelines layer, :mod:`xsection_toolkit.pipelines.ycbv_recording`,
and plugged in through ``open_recording(readers=...)``).

A recording is read into a :class:`Recording`: the frame stems in order, a loader for each :class:`Frame`, the
frames the reader dropped (with the reason) and, where the recording has it, its ground truth (object meshes and
poses, or a voxel grid). Frames are loaded one at a time, so a long recording never sits in memory. A frame's
stem is its colour image's file stem, the name masks and thickness predictions are looked up by.

TUM RGB-D layout (Sturm et al. 2012)::

    DIR/
      rgb.txt          # "timestamp filename" per colour image, e.g. "1305031102.175304 rgb/1305031102.175304.png"
      depth.txt        # the same for the depth images
      groundtruth.txt  # "timestamp tx ty tz qx qy qz qw": the colour camera's pose in the world (camera-to-world,
                       # quaternion x y z w, scalar last), at the motion-capture rate, not at image times
      rgb/*.png        # 8-bit colour
      depth/*.png      # 16-bit, 5000 units per metre, 0 = no measurement, registered to the colour image

Lines starting with ``#`` are comments. Each depth image is paired with the colour image nearest in time (at most
``tolerance_s`` apart, each used once, nearest pairs first); its pose is interpolated at the depth image's time
between the two motion-capture samples around it (translation linearly, rotation by slerp), never extrapolated and
never across a gap longer than ``max_pose_gap_s``. Depth images without a colour image or a pose are dropped and
listed in :attr:`Recording.skipped`. Intrinsics are not stored in the folder: pass them (:func:`parse_intrinsics`;
``fr1``, ``fr2``, ``fr3`` and ``ros`` name the benchmark's published values).

BOP scene (the bop_toolkit's format; what ``xsection scenes`` writes, :mod:`xsection_toolkit.dataset_spec.bop`
holds its names and its reader): ``scene_camera.json`` (per image ``cam_K``, ``depth_scale`` = millimetres per
depth PNG unit, and, where given, ``cam_R_w2c`` / ``cam_t_w2c`` (mm) world-to-camera), ``scene_gt.json`` (per
image the objects, ``cam_R_m2c`` / ``cam_t_m2c`` (mm) model-to-camera, ``obj_id``), ``rgb/<im:06d>.png``,
``depth/<im:06d>.png``, ``mask_visib/<im:06d>_<k:06d>.png`` (the visible mask of gt entry ``k``). The recording
folder is a scene folder or a dataset root holding exactly one ``<split>/<scene>/``. Depth in metres is
``PNG * depth_scale / 1000``; ``world_from_camera`` is the inverse of ``[cam_R_w2c | cam_t_w2c / 1000]``, and
None (no pose: the frame is kept, and ``xsection reconstruct`` skips and counts it unless a pose is estimated)
where ``scene_camera.json`` gives no world pose. Labels: gt entry ``k`` is instance ``k + 1`` (a later entry wins
where visible masks overlap, as other generators' ``mask_visib`` may); a frame whose ``mask_visib`` files are
missing has ``labels`` None and :attr:`Frame.labels_missing` naming the file. Ground truth: with
``DATASET/models/obj_<id:06d>.ply`` (mm) and a world pose, every gt entry of the first posed image at
``world_from_camera @ camera_from_model``.

Voxlets tabletop scene (Firman et al. 2016)::

    SCENE/
      tsdf.dat           # the ground-truth TSDF: raw float16, little-endian, C order over ``shape`` (i slowest)
      tsdf_meta.yaml     # shape [ni, nj, nk], R (9 numbers, row-major), T (3, m), voxelsize (m); optional
                         # floor_height (voxel slices k < floor_height hold the support, outside the evaluation)
      poses/<n>.yaml     # one per frame (or one poses.yaml holding the list): id, image (the depth PNG, relative
                         # to SCENE), depth_scaling, pose (4x4 camera-to-world, m), intrinsics (3x3), optional rgb
                         # and mask paths
      images/<id>.png          # 16-bit depth: metres = value * depth_scaling / 65536, 0 = no measurement
      images/colour_<id>.png   # 8-bit colour (the default when a frame gives no ``rgb``)
      images/mask_<id>.png     # 8-bit foreground mask (255 = object; the default when a frame gives no ``mask``)

Voxel ``(i, j, k)`` has its centre at ``R @ ((i, j, k) + 0.5) * voxelsize + T`` in the world. The recording's
world frame is the grid's own frame (``world_from_camera = inverse([R | T]) @ pose``): the grid's minimum corner is
the origin and its axes are the world axes, so a reconstruction on ``origin 0``, ``voxelsize`` lies on the ground
truth's voxels. Ground-truth occupancy is ``tsdf < 0`` (NaN voxels count as occupied, as the dataset's own loader
reads them) inside the evaluation region ``k >= floor_height``. Instances are the 8-connected components of the
foreground mask.

The toolkit's own sequence (``xsection tabletop``, :mod:`xsection_toolkit.dataset_spec.sequence`): ``depth`` (with
the configured noise), ``K``, ``world_from_camera``, ``rgb`` where rendered, and ``instance`` as labels with the
table's id set to 0 (the objects are what the paper reconstructs); stems ``000000``, ....
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from xsection_toolkit.dataset_spec import bop, sequence
from xsection_toolkit.dataset_spec.camera import CameraError, check_intrinsics, check_rigid, invert_rigid
from xsection_toolkit.dataset_spec.npz import read_npz

TUM_DEPTH_SCALE = 5000.0  # depth PNG units per metre
#: Published colour intrinsics (fx, fy, cx, cy) of the TUM RGB-D sensors at 640x480; ``ros``: the ROS default.
TUM_INTRINSICS = {"fr1": (517.3, 516.5, 318.6, 255.3), "fr2": (520.9, 521.0, 325.1, 249.7),
                  "fr3": (535.4, 539.2, 320.1, 247.6), "ros": (525.0, 525.0, 319.5, 239.5)}
DEFAULT_TOLERANCE_S = 0.02  # the benchmark's own association default
# Motion capture runs at 100 Hz; a longer hole in it is a dropout, across which a pose would be invented.
DEFAULT_MAX_POSE_GAP_S = 0.1
LAYOUTS = ("tum", "bop", "ycbv", "voxlets", "sequence")
VOXLETS_TSDF, VOXLETS_META = "tsdf.dat", "tsdf_meta.yaml"
VOXLETS_DEPTH_DIVISOR = 65536.0  # depth_m = PNG * depth_scaling / 2**16 (the dataset's own reading)
#: Largest ground-truth grid read (voxels): bounds the allocation a hostile tsdf_meta.yaml could ask for.
MAX_VOXELS = 512 ** 3


class RecordingError(ValueError):
    """A recording that cannot be read; the message names the file and the field."""


@dataclass
class Frame:
    """One RGB-D frame of a recording.

    Attributes
    ----------
    stem : str
        The frame's name (its colour image's file stem); masks and predictions are paired by it.
    rgb : (H, W, 3) uint8 or None
        Colour, RGB order; None where the recording has none (a sequence rendered with ``--no-rgb``).
    depth_m : (H, W) float32
        Planar depth in metres, 0 = no measurement.
    K : (3, 3) float64
        Intrinsics, pixel centres at integer coordinates.
    world_from_camera : (4, 4) float64 or None
        Camera pose (OpenCV axes), metres; None where the recording has no pose for it.
    labels : (H, W) int32 or None
        Instance labels (0 = background) where the recording has them.
    timestamp : float or None
        Seconds (TUM: the depth image's time).
    labels_missing : str or None
        Why a recording with labels has none for this frame (the missing file), else None.

    ``world_from_camera is None`` means "no pose": the frame is skipped and counted by ``xsection reconstruct``
    unless its pose-estimation stage fills it in.
    """

    stem: str
    rgb: np.ndarray | None
    depth_m: np.ndarray
    K: np.ndarray
    world_from_camera: np.ndarray | None
    labels: np.ndarray | None = None
    timestamp: float | None = None
    labels_missing: str | None = None


@dataclass
class Recording:
    """A recording's frames, read lazily.

    Attributes
    ----------
    path : Path
        The recording folder.
    layout : str
        One of :data:`LAYOUTS`.
    stems : list of str
        Frame stems in time order (frames the reader kept).
    loader : callable
        ``loader(i) -> Frame`` for ``stems[i]``.
    skipped : list of dict
        ``{"stem", "reason", "detail"}`` for every frame the reader dropped: reason ``"no_rgb"`` (no colour image
        in time) or ``"no_pose"``.
    has_labels : bool
        Whether frames carry instance labels.
    ground_truth : dict or None
        Meshes: ``{"objects": [{"name", "mesh" (path), "world_from_object" (4, 4) m, "instance", "mesh_scale"
        (metres per mesh unit, 1 where absent)}, ...]}`` (a rendered sequence, BOP, YCB-Video); or a voxel grid
        (Voxlets): ``{"voxels": {"occupied" (ni, nj, nk) bool, "region" (ni, nj, nk) bool, "origin" (3,) m,
        "voxel_size" m, "source" (path)}}`` on the lattice ``origin + (index + 0.5) * voxel_size``.
    """

    path: Path
    layout: str
    stems: list
    loader: Callable[[int], Frame]
    skipped: list = field(default_factory=list)
    has_labels: bool = False
    ground_truth: dict | None = None

    def __len__(self) -> int:
        return len(self.stems)

    def frame(self, i: int) -> Frame:
        """The :class:`Frame` ``stems[i]``."""
        return self.loader(i)


# --- intrinsics ---------------------------------------------------------------------------------------------------


def parse_intrinsics(spec: str) -> np.ndarray:
    """(3, 3) float64 K from ``fr1|fr2|fr3|ros``, ``"fx,fy,cx,cy"`` or a file.

    The file holds 4 numbers (fx fy cx cy) or 9 (K row-major), separated by spaces, commas or newlines (``#``
    comments allowed).
    """
    spec = str(spec).strip()
    if spec.lower() in TUM_INTRINSICS:
        values, where = TUM_INTRINSICS[spec.lower()], f"--intrinsics {spec}"
    elif Path(spec).is_file():
        text = "\n".join(line.split("#")[0] for line in Path(spec).read_text().splitlines())
        values, where = _numbers(text.replace(",", " ").split(), f"{spec}: intrinsics"), spec
    elif "," in spec:
        values, where = _numbers(spec.split(","), f"--intrinsics {spec!r}"), f"--intrinsics {spec}"
    else:
        raise RecordingError(f"--intrinsics {spec!r}: expected fr1, fr2, fr3, ros, 'fx,fy,cx,cy' or an existing file")
    if len(values) == 4:
        fx, fy, cx, cy = values
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    elif len(values) == 9:
        K = np.array(values, dtype=np.float64).reshape(3, 3)
    else:
        raise RecordingError(f"{where}: expected 4 numbers (fx fy cx cy) or 9 (K row-major), got {len(values)}")
    if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0):
        raise RecordingError(f"{where}: focal lengths must be finite and positive, got {K.tolist()}")
    return K


def _numbers(tokens, where: str) -> list[float]:
    try:
        return [float(t) for t in tokens if t.strip()]
    except ValueError as exc:
        raise RecordingError(f"{where}: not a number ({exc})") from None


# --- TUM text files ------------------------------------------------------------------------------------------------


def read_list(path: Path) -> list[tuple[float, str]]:
    """``[(timestamp s, filename), ...]`` of a TUM ``rgb.txt`` / ``depth.txt``, in file order."""
    rows = []
    for n, fields in _rows(path):
        if len(fields) < 2:
            raise RecordingError(f"{path}:{n}: expected 'timestamp filename', got {' '.join(fields)!r}")
        rows.append((_float(fields[0], path, n, "timestamp"), fields[1]))
    return rows


def read_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Times (N,) float64 s, strictly increasing, and poses (N, 4, 4) float64 world_from_camera of a TUM
    ``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``); repeated timestamps keep their first line."""
    names = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw")
    times, poses = [], []
    for n, fields in _rows(path):
        if len(fields) != 8:
            raise RecordingError(f"{path}:{n}: expected 8 fields '{' '.join(names)}', got {len(fields)}")
        v = [_float(f, path, n, name) for f, name in zip(fields, names)]
        q = np.array(v[4:8])
        norm = float(np.linalg.norm(q))
        if not math.isfinite(norm) or norm < 1e-6:
            raise RecordingError(f"{path}:{n}: quaternion qx qy qz qw has norm {norm}")
        T = np.eye(4)
        T[:3, :3] = quaternion_matrix(q / norm)
        T[:3, 3] = v[1:4]
        times.append(v[0])
        poses.append(T)
    if not times:
        return np.zeros(0), np.zeros((0, 4, 4))
    t, T = np.array(times), np.stack(poses)
    order = np.argsort(t, kind="stable")
    t, T = t[order], T[order]
    keep = np.concatenate([[True], np.diff(t) > 0])
    return t[keep], T[keep]


def _rows(path: Path):
    for n, line in enumerate(Path(path).read_text().splitlines(), start=1):
        line = line.strip()
        if line and not line.startswith("#"):
            yield n, line.split()


def _float(text: str, path: Path, line: int, name: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise RecordingError(f"{path}:{line}: field '{name}' is not a number: {text!r}") from None
    if not math.isfinite(value):
        raise RecordingError(f"{path}:{line}: field '{name}' is {text}")
    return value


# --- association and interpolation ----------------------------------------------------------------------------------


def quaternion_matrix(q) -> np.ndarray:
    """(3, 3) float64 rotation of a unit quaternion given as ``(qx, qy, qz, qw)`` (scalar last, TUM's order)."""
    x, y, z, w = (float(c) for c in q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def associate(times_a, times_b, tolerance_s: float = DEFAULT_TOLERANCE_S) -> list[tuple[int, int]]:
    """Pairs ``(i, j)`` of ``times_a[i]`` and ``times_b[j]`` (seconds) at most ``tolerance_s`` apart, each index used
    once, the nearest pairs taken first (the benchmark's ``associate.py`` rule); sorted by ``i``."""
    a, b = np.asarray(times_a, np.float64), np.asarray(times_b, np.float64)
    if not len(a) or not len(b):
        return []
    order_b = np.argsort(b)
    sb = b[order_b]
    candidates = []
    # Nearest in b for each a, both neighbours, then greedy by distance: cheaper than all pairs.
    pos = np.searchsorted(sb, a)
    for i, p in enumerate(pos):
        for k in (p - 2, p - 1, p, p + 1):
            if 0 <= k < len(sb) and abs(sb[k] - a[i]) <= tolerance_s:
                candidates.append((abs(sb[k] - a[i]), i, int(order_b[k])))
    used_a, used_b, pairs = set(), set(), []
    for _, i, j in sorted(candidates):
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    return sorted(pairs)


def interpolate_poses(times, poses, query, max_gap_s: float = DEFAULT_MAX_POSE_GAP_S) -> list:
    """(4, 4) float64 poses at ``query`` times (seconds): translation linear, rotation slerp between the samples
    around each time; None where the time lies outside ``times`` or its samples are more than ``max_gap_s`` apart.

    ``times``: (N,) strictly increasing s; ``poses``: (N, 4, 4) rigid.
    """
    times, poses = np.asarray(times, np.float64), np.asarray(poses, np.float64)
    out = []
    for t in np.asarray(query, np.float64):
        k = int(np.searchsorted(times, t, side="right"))
        if k and times[k - 1] == t:
            out.append(poses[k - 1].copy())
            continue
        if k == 0 or k == len(times) or times[k] - times[k - 1] > max_gap_s + 1e-9:  # 1e-9: rounding in the file
            out.append(None)
            continue
        s = (t - times[k - 1]) / (times[k] - times[k - 1])
        T = np.eye(4)
        T[:3, :3] = _slerp(poses[k - 1][:3, :3], poses[k][:3, :3], s)
        T[:3, 3] = (1 - s) * poses[k - 1][:3, 3] + s * poses[k][:3, 3]
        out.append(T)
    return out


def _slerp(R0: np.ndarray, R1: np.ndarray, s: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation, Slerp

    return Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([R0, R1])))([s]).as_matrix()[0]


# --- readers ------------------------------------------------------------------------------------------------------


def detect_layout(path: Path) -> str:
    """One of :data:`LAYOUTS` for a recording folder; RecordingError naming what was looked for otherwise."""
    path = Path(path)
    if not path.is_dir():
        raise RecordingError(f"{path}: no such recording folder")
    if (path / "rgb.txt").is_file() and (path / "depth.txt").is_file():
        return "tum"
    if (path / sequence.DESCRIPTION).is_file() and (path / sequence.FRAMES_DIR).is_dir():
        return "sequence"
    if (path / bop.SCENE_CAMERA).is_file() or _bop_scenes_under(path):
        return "bop"
    if (path / VOXLETS_TSDF).is_file() or (path / VOXLETS_META).is_file():
        return "voxlets"
    if (path / "classes.txt").is_file() and (path / "data").is_dir() or any(path.glob("[0-9]*-meta.mat")):
        return "ycbv"
    raise RecordingError(f"{path}: not a known recording layout: expected rgb.txt and depth.txt (TUM RGB-D), "
                         f"{bop.SCENE_CAMERA} (a BOP scene, or a BOP root with one <split>/<scene>/), "
                         f"{VOXLETS_TSDF} and {VOXLETS_META} (a Voxlets scene), <frame>-meta.mat or classes.txt and "
                         f"data/ (YCB-Video) or {sequence.DESCRIPTION} and {sequence.FRAMES_DIR}/ (xsection tabletop)")


def open_recording(path: Path, layout: str = "auto", K: np.ndarray | None = None,
                   tolerance_s: float = DEFAULT_TOLERANCE_S, max_pose_gap_s: float = DEFAULT_MAX_POSE_GAP_S,
                   readers: dict | None = None, poses_required: bool = True) -> Recording:
    """Open a recording folder as ``layout`` (``"auto"`` detects it); ``K`` (3, 3) overrides stored intrinsics and
    is required for TUM. ``readers``: layout -> ``reader(path, K) -> Recording`` for layouts read above this layer
    (``"ycbv"``). ``poses_required=False``: a TUM folder without ``groundtruth.txt`` opens with no poses (every
    ``world_from_camera`` None), for a caller that estimates them."""
    path = Path(path)
    if layout == "auto":
        layout = detect_layout(path)
    if layout in (readers or {}):
        return readers[layout](path, K)
    if layout == "tum":
        return open_tum(path, K, tolerance_s, max_pose_gap_s, poses_required)
    if layout == "sequence":
        return open_sequence(path, K)
    if layout == "bop":
        return open_bop(path, K)
    if layout == "voxlets":
        return open_voxlets(path, K)
    if layout in LAYOUTS:
        raise RecordingError(f"--format {layout}: its reader lives in the pipelines layer; open it through "
                             "xsection reconstruct")
    raise RecordingError(f"--format {layout}: unknown layout (known: auto, {', '.join(LAYOUTS)})")


def open_tum(path: Path, K: np.ndarray | None, tolerance_s: float = DEFAULT_TOLERANCE_S,
             max_pose_gap_s: float = DEFAULT_MAX_POSE_GAP_S, poses_required: bool = True) -> Recording:
    """A TUM RGB-D folder (module docstring) as a :class:`Recording`; ``K`` (3, 3) is required. Without
    ``groundtruth.txt`` it is an error, or, with ``poses_required=False``, every frame has no pose (None)."""
    path = Path(path)
    for name in ("rgb.txt", "depth.txt"):
        if not (path / name).is_file():
            raise RecordingError(f"{path / name}: missing (a TUM RGB-D recording lists its images there)")
    if K is None:
        raise RecordingError(f"{path}: a TUM RGB-D folder does not store intrinsics; pass --intrinsics "
                             "fr1|fr2|fr3|ros|fx,fy,cx,cy|FILE")
    gt_path = path / "groundtruth.txt"
    has_gt = gt_path.is_file()
    if not has_gt and poses_required:
        raise RecordingError(f"{gt_path}: missing; reconstruction needs camera poses ('timestamp tx ty tz qx qy qz "
                             "qw', camera-to-world), or estimate them: xsection reconstruct --poses estimate")
    rgb, depth = read_list(path / "rgb.txt"), read_list(path / "depth.txt")
    for name, rows in (("depth.txt", depth), ("rgb.txt", rgb)):
        if not rows:
            raise RecordingError(f"{path / name}: no images listed (empty recording)")
    gt_t, gt_T = read_groundtruth(gt_path) if has_gt else (np.zeros(0), np.zeros((0, 4, 4)))
    if has_gt and not len(gt_t):
        raise RecordingError(f"{gt_path}: no poses (empty file); reconstruction needs camera poses")
    for name, rows in (("rgb.txt", rgb), ("depth.txt", depth)):
        for _, f in rows:
            if not (path / f).is_file():
                raise RecordingError(f"{path / name}: lists {f}, which does not exist")
    order = sorted(range(len(depth)), key=lambda i: depth[i][0])
    depth = [depth[i] for i in order]
    pairs = dict(associate([t for t, _ in depth], [t for t, _ in rgb], tolerance_s))
    if not pairs:
        raise RecordingError(f"{path / 'depth.txt'}: no depth timestamp has an rgb.txt timestamp within "
                             f"{tolerance_s} s (depth {depth[0][0]:.6f}-{depth[-1][0]:.6f} s, rgb "
                             f"{rgb[0][0]:.6f}-{rgb[-1][0]:.6f} s); check the files or the tolerance")
    poses = interpolate_poses(gt_t, gt_T, [t for t, _ in depth], max_pose_gap_s) if has_gt else None
    kept, skipped = [], []
    for i, (t, f) in enumerate(depth):
        if i not in pairs:
            skipped.append({"stem": Path(f).stem, "reason": "no_rgb",
                            "detail": f"{f}: no rgb.txt image within {tolerance_s} s"})
        elif poses is None:  # no groundtruth.txt: kept without a pose, to be estimated
            kept.append((Path(rgb[pairs[i]][1]).stem, path / rgb[pairs[i]][1], path / f, t, None))
        elif poses[i] is None:
            skipped.append({"stem": Path(rgb[pairs[i]][1]).stem, "reason": "no_pose",
                            "detail": f"{f}: no groundtruth.txt pose at {t:.6f} s (outside {gt_t[0]:.3f}-"
                            f"{gt_t[-1]:.3f} s or in a gap over {max_pose_gap_s} s)"})
        else:
            kept.append((Path(rgb[pairs[i]][1]).stem, path / rgb[pairs[i]][1], path / f, t, poses[i]))
    if not kept:
        raise RecordingError(f"{gt_path}: no depth image of depth.txt lies within the poses' time range "
                             f"{gt_t[0]:.3f}-{gt_t[-1]:.3f} s")
    K = np.asarray(K, np.float64)

    def load(i: int) -> Frame:
        stem, rgb_path, depth_path, t, T = kept[i]
        d = read_tum_depth(depth_path)
        c = cv2.imread(str(rgb_path), cv2.IMREAD_COLOR)
        if c is None:
            raise RecordingError(f"{rgb_path}: not a readable image")
        if c.shape[:2] != d.shape:
            raise RecordingError(f"{rgb_path}: size {c.shape[1]}x{c.shape[0]} differs from its depth image "
                                 f"{depth_path.name} ({d.shape[1]}x{d.shape[0]})")
        check_intrinsics(K, d.shape[1], d.shape[0], where=f"--intrinsics for {depth_path}")
        return Frame(stem, c[..., ::-1].copy(), d, K.copy(), None if T is None else T.copy(), None, t)

    return Recording(path, "tum", [k[0] for k in kept], load, skipped, has_labels=False)


def read_tum_depth(path: Path) -> np.ndarray:
    """(H, W) float32 metres of a TUM 16-bit depth PNG (``TUM_DEPTH_SCALE`` units per metre, 0 = none)."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise RecordingError(f"{path}: not a readable image")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise RecordingError(f"{path}: depth must be a single-channel 16-bit PNG ({TUM_DEPTH_SCALE:.0f} units per "
                             f"metre), got {raw.dtype} with shape {raw.shape}")
    return (raw.astype(np.float32) / np.float32(TUM_DEPTH_SCALE)).astype(np.float32)


def open_sequence(path: Path, K: np.ndarray | None = None) -> Recording:
    """A sequence of ``xsection tabletop`` as a :class:`Recording` with labels (table id 0) and ground truth."""
    path = Path(path)
    description = sequence.load_description(path)
    files = sorted((path / sequence.FRAMES_DIR).glob("[0-9]*.npz"))
    if not files:
        raise RecordingError(f"{path / sequence.FRAMES_DIR}: no frames (empty recording)")
    table = description.get("table_instance")

    def load(i: int) -> Frame:
        p = files[i]
        data = read_npz(p, ("depth", "K", "world_from_camera"), what="frame")
        labels = None
        if "instance" in data:
            labels = data["instance"].astype(np.int32)
            if table is not None:
                labels[labels == int(table)] = 0
        rgb = data.get("rgb")
        return Frame(p.stem, None if rgb is None else np.asarray(rgb[..., :3], np.uint8),
                     data["depth"].astype(np.float32), np.asarray(data["K"] if K is None else K, np.float64),
                     np.asarray(data["world_from_camera"], np.float64), labels)

    objects = description.get("objects") or []
    truth = {"objects": objects} if objects else None
    return Recording(path, "sequence", [p.stem for p in files], load, [], has_labels=True, ground_truth=truth)


# --- BOP scenes -------------------------------------------------------------------------------------------------


def _bop_scenes_under(root: Path) -> list[Path]:
    """Scene folders ``root/<split>/<scene>/`` holding a ``scene_camera.json`` (a BOP dataset root)."""
    return sorted(p.parent for p in Path(root).glob(f"*/*/{bop.SCENE_CAMERA}"))


def _load_json(path: Path, what: str):
    import json

    if not path.is_file():
        raise RecordingError(f"{path}: missing ({what})")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise RecordingError(f"{path}: not JSON ({exc})") from None


def _rigid(fields: dict, r_key: str, t_key: str, where: str) -> np.ndarray:
    """(4, 4) float64 rigid transform from a row-major rotation ``fields[r_key]`` (9 numbers) and translation
    ``fields[t_key]`` (3, in the file's unit), refused naming the field unless finite and a rotation."""
    T = np.eye(4)
    T[:3, :3] = _finite_numbers(fields[r_key], 9, f"{where}: field '{r_key}'").reshape(3, 3)
    T[:3, 3] = _finite_numbers(fields[t_key], 3, f"{where}: field '{t_key}'")
    try:
        check_rigid(T, f"{where}: field '{r_key}'")
    except CameraError as exc:
        raise RecordingError(str(exc)) from None
    return T


def _finite_numbers(value, n: int, where: str) -> np.ndarray:
    """(n,) float64 of a JSON list of ``n`` finite numbers (nested lists flattened); RecordingError otherwise."""
    try:
        a = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise RecordingError(f"{where}: expected {n} numbers, got {value!r}"[:300]) from None
    if a.size != n or not np.all(np.isfinite(a)):
        raise RecordingError(f"{where}: expected {n} finite numbers, got {a.size} ({value!r})"[:300])
    return a


def _check_bop_records(scene: Path) -> tuple[dict, dict]:
    """``scene_camera.json`` and ``scene_gt.json`` of a scene, every field the reader uses checked (the message
    names the file, the image id and the field)."""
    cam_path, gt_path = scene / bop.SCENE_CAMERA, scene / bop.SCENE_GT
    cameras = _load_json(cam_path, "per-image cam_K and depth_scale")
    gts = _load_json(gt_path, "per-image object poses and obj_id")
    if not isinstance(cameras, dict) or not cameras:
        raise RecordingError(f"{cam_path}: no images (empty recording)")
    if not isinstance(gts, dict):
        raise RecordingError(f"{gt_path}: expected an object of image id -> list of objects")
    for key, cam in cameras.items():
        where = f"{cam_path}: image {key}"
        if not str(key).isdigit():
            raise RecordingError(f"{cam_path}: image id {key!r} is not a non-negative integer")
        if not isinstance(cam, dict):
            raise RecordingError(f"{where}: expected an object with cam_K and depth_scale")
        if "cam_K" not in cam:
            raise RecordingError(f"{where}: field 'cam_K' missing (intrinsics, 9 numbers row-major)")
        _finite_numbers(cam["cam_K"], 9, f"{where}: field 'cam_K'")
        if "depth_scale" not in cam:
            raise RecordingError(f"{where}: field 'depth_scale' missing (millimetres per depth PNG unit); the depth "
                                 "cannot be read without it")
        scale = _finite_numbers(cam["depth_scale"], 1, f"{where}: field 'depth_scale'")[0]
        if not scale > 0:
            raise RecordingError(f"{where}: field 'depth_scale' must be positive (mm per unit), got {scale}")
        has_r, has_t = "cam_R_w2c" in cam, "cam_t_w2c" in cam
        if has_r != has_t:
            raise RecordingError(f"{where}: field '{'cam_t_w2c' if has_r else 'cam_R_w2c'}' missing (the world pose "
                                 "needs both cam_R_w2c and cam_t_w2c)")
        if has_r:
            _rigid(cam, "cam_R_w2c", "cam_t_w2c", where)  # checked here; bop.read_scene builds the pose
        entries = gts.get(key, [])
        if not isinstance(entries, list):
            raise RecordingError(f"{gt_path}: image {key}: expected a list of objects")
        for k, g in enumerate(entries):
            for name, n in (("cam_R_m2c", 9), ("cam_t_m2c", 3), ("obj_id", 1)):
                if not isinstance(g, dict) or name not in g:
                    raise RecordingError(f"{gt_path}: image {key}: object {k}: field '{name}' missing")
                _finite_numbers(g[name], n, f"{gt_path}: image {key}: object {k}: field '{name}'")
    return cameras, gts


def open_bop(path: Path, K: np.ndarray | None = None) -> Recording:
    """A BOP scene folder, or a BOP dataset root with one scene (module docstring), as a :class:`Recording`;
    ``K`` (3, 3) overrides ``cam_K``."""
    path = Path(path)
    scene = path
    if not (path / bop.SCENE_CAMERA).is_file():
        scenes = _bop_scenes_under(path)
        if not scenes:
            raise RecordingError(f"{path / bop.SCENE_CAMERA}: missing (not a BOP scene, and no <split>/<scene>/"
                                 f"{bop.SCENE_CAMERA} below it)")
        if len(scenes) > 1:
            names = ", ".join(str(s.relative_to(path)) for s in scenes[:8])
            raise RecordingError(f"{path}: a BOP root with {len(scenes)} scenes ({names}{', ...' if len(scenes) > 8 else ''}); "
                                 "pass one scene folder")
        scene = scenes[0]
    _check_bop_records(scene)
    try:
        images = bop.read_scene(scene)
    except bop.BopError as exc:
        raise RecordingError(str(exc)) from None
    has_labels = (scene / bop.MASK_VISIB_DIR).is_dir()
    for im in images:
        depth_path = scene / bop.DEPTH_DIR / bop.image_name(im.im_id)
        if not depth_path.is_file():
            raise RecordingError(f"{depth_path}: missing (depth of image {im.im_id} in {bop.SCENE_CAMERA})")
    override = None if K is None else np.asarray(K, np.float64)

    def load(i: int) -> Frame:
        im = images[i]
        rgb_path = scene / bop.RGB_DIR / bop.image_name(im.im_id)
        try:
            depth_m = (im.depth_mm() / 1000.0).astype(np.float32)
            rgb = im.rgb() if rgb_path.is_file() else None
        except bop.BopError as exc:
            raise RecordingError(str(exc)) from None
        if rgb is not None and rgb.shape[:2] != depth_m.shape:
            raise RecordingError(f"{rgb_path}: size {rgb.shape[1]}x{rgb.shape[0]} differs from its depth image "
                                 f"({depth_m.shape[1]}x{depth_m.shape[0]})")
        Ki = im.K if override is None else override
        check_intrinsics(Ki, depth_m.shape[1], depth_m.shape[0], where=f"{scene / bop.SCENE_CAMERA}: image "
                         f"{im.im_id}: field 'cam_K'")
        labels, missing = None, None
        if has_labels:
            labels, missing = _bop_labels(scene, im, depth_m.shape)
        pose = None if im.world_from_camera is None else im.world_from_camera.copy()
        return Frame(Path(bop.image_name(im.im_id)).stem, rgb, depth_m, np.array(Ki, np.float64), pose, labels,
                     None, missing)

    return Recording(scene, "bop", [Path(bop.image_name(im.im_id)).stem for im in images], load, [],
                     has_labels=has_labels, ground_truth=_bop_ground_truth(scene, images))


def _bop_labels(scene: Path, im, shape) -> tuple[np.ndarray | None, str | None]:
    """(labels (H, W) int32 with gt entry k as k + 1, None) or (None, what is missing)."""
    labels = np.zeros(shape, np.int32)
    for k in range(len(im.obj_ids)):
        path = scene / bop.MASK_VISIB_DIR / bop.mask_name(im.im_id, k)
        if not path.is_file():
            return None, f"{path}: missing (visible mask of gt entry {k}, obj_id {int(im.obj_ids[k])})"
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.ndim != 2 or raw.shape != tuple(shape):
            got = "unreadable" if raw is None else f"shape {raw.shape}"
            raise RecordingError(f"{path}: a visible mask must be a single-channel image of the depth's size "
                                 f"{tuple(shape)}, got {got}")
        labels[raw > 127] = k + 1
    return labels, None


def _bop_ground_truth(scene: Path, images) -> dict | None:
    """Every gt entry of the first image with a world pose, in the world (models in mm); None without models or
    world poses."""
    root = scene.parent.parent
    posed = [im for im in images if im.world_from_camera is not None and len(im.obj_ids)]
    if not posed:
        return None
    first = posed[0]
    objects = []
    for k, (obj_id, T) in enumerate(zip(first.obj_ids, first.camera_from_model)):
        mesh = bop.model_path(root, int(obj_id))
        if not mesh.is_file():
            return None
        objects.append({"name": f"obj_{int(obj_id):06d} (gt {k})", "mesh": str(mesh), "instance": k + 1,
                        "world_from_object": (first.world_from_camera @ T).tolist(), "mesh_scale": 0.001})
    return {"objects": objects, "from_image": first.im_id}


# --- Voxlets tabletop scenes ----------------------------------------------------------------------------------


def _load_yaml(path: Path):
    import yaml

    if not path.is_file():
        raise RecordingError(f"{path}: missing")
    try:
        return yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise RecordingError(f"{path}: not YAML ({str(exc).splitlines()[0]})") from None


def read_voxlets_grid(scene: Path) -> dict:
    """The ground truth of a Voxlets scene: ``tsdf`` (ni, nj, nk) float32 m (as stored, NaN kept),
    ``grid_from_world`` (4, 4) (the inverse of ``[R | T]``), ``voxel_size`` m, ``floor_height`` (voxel slices)."""
    scene = Path(scene)
    meta_path, dat_path = scene / VOXLETS_META, scene / VOXLETS_TSDF
    meta = _load_yaml(meta_path)
    if not isinstance(meta, dict):
        raise RecordingError(f"{meta_path}: expected a mapping with shape, R, T and voxelsize")
    for name in ("shape", "R", "T", "voxelsize"):
        if name not in meta:
            raise RecordingError(f"{meta_path}: field '{name}' missing")
    shape = _finite_numbers(meta["shape"], 3, f"{meta_path}: field 'shape'")
    if np.any(shape < 1) or np.any(shape != np.round(shape)):
        raise RecordingError(f"{meta_path}: field 'shape' must be 3 positive integers, got {meta['shape']}")
    shape = tuple(int(v) for v in shape)
    if math.prod(shape) > MAX_VOXELS:
        raise RecordingError(f"{meta_path}: field 'shape' {list(shape)} has {math.prod(shape)} voxels, over the "
                             f"{MAX_VOXELS} this reader allocates")
    vs = float(_finite_numbers(meta["voxelsize"], 1, f"{meta_path}: field 'voxelsize'")[0])
    if not 0 < vs < 1:
        raise RecordingError(f"{meta_path}: field 'voxelsize' must be in metres, 0 < voxelsize < 1, got {vs}")
    G = _rigid(meta, "R", "T", str(meta_path))
    floor = meta.get("floor_height", 0)
    if isinstance(floor, bool) or not isinstance(floor, int) or not 0 <= floor <= shape[2]:
        raise RecordingError(f"{meta_path}: field 'floor_height' must be an integer 0..{shape[2]} (voxels), got {floor!r}")
    if not dat_path.is_file():
        raise RecordingError(f"{dat_path}: missing (the ground-truth TSDF)")
    want = math.prod(shape) * 2
    got = dat_path.stat().st_size
    if got != want:
        raise RecordingError(f"{dat_path}: {got} bytes, but float16 over field 'shape' {list(shape)} of {meta_path.name} "
                             f"is {want} bytes")
    tsdf = np.fromfile(dat_path, dtype="<f2").reshape(shape).astype(np.float32)
    return {"tsdf": tsdf, "grid_from_world": invert_rigid(G, f"{meta_path}: R, T"), "voxel_size": vs,
            "floor_height": int(floor)}


def _voxlets_frames(scene: Path) -> list[tuple[Path, dict]]:
    """``(yaml path, record)`` of every frame, in file order (``poses/*.yaml`` sorted, or ``poses.yaml``'s list)."""
    files = sorted((scene / "poses").glob("*.yaml")) if (scene / "poses").is_dir() else []
    if files:
        return [(f, _load_yaml(f)) for f in files]
    if (scene / "poses.yaml").is_file():
        records = _load_yaml(scene / "poses.yaml")
        if not isinstance(records, list):
            raise RecordingError(f"{scene / 'poses.yaml'}: expected a list of frames")
        return [(scene / "poses.yaml", r) for r in records]
    raise RecordingError(f"{scene}: no frames (empty recording): expected poses/<frame>.yaml or poses.yaml")


def open_voxlets(path: Path, K: np.ndarray | None = None) -> Recording:
    """A Voxlets scene folder (module docstring) as a :class:`Recording` in the grid's frame, with labels and the
    voxel ground truth; ``K`` (3, 3) overrides the frames' intrinsics."""
    scene = Path(path)
    grid = read_voxlets_grid(scene)
    frames = []
    for n, (f, rec) in enumerate(_voxlets_frames(scene)):
        where = f"{f}" if f.name != "poses.yaml" else f"{f}: frame {n}"
        if not isinstance(rec, dict):
            raise RecordingError(f"{where}: expected a mapping with image, depth_scaling, pose and intrinsics")
        for name in ("image", "depth_scaling", "pose", "intrinsics"):
            if name not in rec:
                raise RecordingError(f"{where}: field '{name}' missing"
                                     + (" (depth PNG units -> metres: value * depth_scaling / 65536)"
                                        if name == "depth_scaling" else ""))
        scaling = float(_finite_numbers(rec["depth_scaling"], 1, f"{where}: field 'depth_scaling'")[0])
        if not scaling > 0:
            raise RecordingError(f"{where}: field 'depth_scaling' must be positive, got {scaling}")
        pose = _finite_numbers(rec["pose"], 16, f"{where}: field 'pose'").reshape(4, 4)
        try:
            check_rigid(pose, f"{where}: field 'pose'")
        except CameraError as exc:
            raise RecordingError(str(exc)) from None
        Ki = _finite_numbers(rec["intrinsics"], 9, f"{where}: field 'intrinsics'").reshape(3, 3)
        image = str(rec["image"])
        fid = str(rec.get("id", Path(image).stem))
        depth_path = _inside(scene, image, f"{where}: field 'image'")
        if not depth_path.is_file():
            raise RecordingError(f"{where}: field 'image': {depth_path} does not exist")
        rgb_rel = str(rec["rgb"]) if "rgb" in rec else image.replace("/", "/colour_")
        rgb_path = _inside(scene, rgb_rel, f"{where}: field 'rgb'")
        if "rgb" in rec and not rgb_path.is_file():
            raise RecordingError(f"{where}: field 'rgb': {rgb_path} does not exist")
        mask_path = _inside(scene, str(rec.get("mask", f"images/mask_{fid}.png")), f"{where}: field 'mask'")
        stem = rgb_path.stem if rgb_path.is_file() else depth_path.stem
        frames.append((stem, depth_path, rgb_path if rgb_path.is_file() else None, mask_path, scaling,
                       grid["grid_from_world"] @ pose, Ki if K is None else np.asarray(K, np.float64)))
    if not frames:
        raise RecordingError(f"{scene}: no frames (empty recording)")
    stems = [f[0] for f in frames]
    if len(set(stems)) != len(stems):
        raise RecordingError(f"{scene}: two frames share an image stem; masks and predictions are paired by it")

    def load(i: int) -> Frame:
        stem, depth_path, rgb_path, mask_path, scaling, T, Ki = frames[i]
        raw = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.ndim != 2 or raw.dtype != np.uint16:
            got = "unreadable" if raw is None else f"{raw.dtype} with shape {raw.shape}"
            raise RecordingError(f"{depth_path}: depth must be a single-channel 16-bit PNG, got {got}")
        depth = (raw.astype(np.float64) * scaling / VOXLETS_DEPTH_DIVISOR).astype(np.float32)
        rgb = None
        if rgb_path is not None:
            c = cv2.imread(str(rgb_path), cv2.IMREAD_COLOR)
            if c is None or c.shape[:2] != depth.shape:
                raise RecordingError(f"{rgb_path}: unreadable or not the depth image's size {depth.shape}")
            rgb = c[..., ::-1].copy()
        check_intrinsics(Ki, depth.shape[1], depth.shape[0], where=f"intrinsics of {stem}")
        labels, missing = None, None
        if mask_path.is_file():
            m = cv2.imread(str(mask_path), cv2.IMREAD_UNCHANGED)
            if m is None or m.shape[:2] != depth.shape:
                raise RecordingError(f"{mask_path}: unreadable or not the depth image's size {depth.shape}")
            fg = (m if m.ndim == 2 else m[..., 0]) > 127
            labels = cv2.connectedComponents(fg.astype(np.uint8), connectivity=8)[1].astype(np.int32)
        else:
            missing = f"{mask_path}: missing (foreground mask of frame {stem})"
        return Frame(stem, rgb, depth, np.array(Ki, np.float64), T.copy(), labels, None, missing)

    tsdf = grid["tsdf"]
    occupied = np.isnan(tsdf) | (tsdf < 0)
    region = np.zeros(tsdf.shape, bool)
    region[:, :, grid["floor_height"]:] = True
    truth = {"voxels": {"occupied": occupied, "region": region, "origin": np.zeros(3), "voxel_size": grid["voxel_size"],
                        "source": str(scene / VOXLETS_TSDF)}}
    return Recording(scene, "voxlets", stems, load, [], has_labels=True, ground_truth=truth)


def _inside(scene: Path, relative: str, where: str) -> Path:
    """``scene / relative``, refused when it leaves the scene folder (a hostile path in a frame's YAML)."""
    p = (scene / relative).resolve()
    if not p.is_relative_to(scene.resolve()):
        raise RecordingError(f"{where}: {relative!r} points outside the scene folder {scene}")
    return p
