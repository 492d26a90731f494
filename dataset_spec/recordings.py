"""RGB-D recordings as one frame type: TUM RGB-D folders and the toolkit's own rendered sequences.

A recording is read into a :class:`Recording`: the frame stems in order, a loader for each :class:`Frame`, the
frames the reader dropped (with the reason) and, for a rendered sequence, its ground truth (object meshes and
poses). Frames are loaded one at a time, so a long recording never sits in memory.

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
``fr1``, ``fr2``, ``fr3`` and ``ros`` name the benchmark's published values). A frame's stem is its colour image's
file stem, the name masks and thickness predictions are looked up by.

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

from xsection_toolkit.dataset_spec import sequence
from xsection_toolkit.dataset_spec.camera import check_intrinsics

TUM_DEPTH_SCALE = 5000.0  # depth PNG units per metre
#: Published colour intrinsics (fx, fy, cx, cy) of the TUM RGB-D sensors at 640x480; ``ros``: the ROS default.
TUM_INTRINSICS = {"fr1": (517.3, 516.5, 318.6, 255.3), "fr2": (520.9, 521.0, 325.1, 249.7),
                  "fr3": (535.4, 539.2, 320.1, 247.6), "ros": (525.0, 525.0, 319.5, 239.5)}
DEFAULT_TOLERANCE_S = 0.02  # the benchmark's own association default
# Motion capture runs at 100 Hz; a longer hole in it is a dropout, across which a pose would be invented.
DEFAULT_MAX_POSE_GAP_S = 0.1
LAYOUTS = ("tum", "sequence")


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
    """

    stem: str
    rgb: np.ndarray | None
    depth_m: np.ndarray
    K: np.ndarray
    world_from_camera: np.ndarray | None
    labels: np.ndarray | None = None
    timestamp: float | None = None


@dataclass
class Recording:
    """A recording's frames, read lazily.

    Attributes
    ----------
    path : Path
        The recording folder.
    layout : str
        ``"tum"`` or ``"sequence"``.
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
        For a rendered sequence: ``{"objects": [{"name", "mesh", "world_from_object", "instance"}, ...]}``.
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
    """``"tum"`` or ``"sequence"`` for a recording folder; RecordingError naming what was looked for otherwise."""
    path = Path(path)
    if not path.is_dir():
        raise RecordingError(f"{path}: no such recording folder")
    if (path / "rgb.txt").is_file() and (path / "depth.txt").is_file():
        return "tum"
    if (path / sequence.DESCRIPTION).is_file() and (path / sequence.FRAMES_DIR).is_dir():
        return "sequence"
    hint = ""
    if (path / "scene_camera.json").is_file() or (path / "scene_gt.json").is_file():
        hint = " (it looks like a BOP scene: format 'bop' is not supported yet)"
    raise RecordingError(f"{path}: not a known recording layout: expected rgb.txt and depth.txt (TUM RGB-D) or "
                         f"{sequence.DESCRIPTION} and {sequence.FRAMES_DIR}/ (xsection tabletop){hint}")


def open_recording(path: Path, layout: str = "auto", K: np.ndarray | None = None,
                   tolerance_s: float = DEFAULT_TOLERANCE_S, max_pose_gap_s: float = DEFAULT_MAX_POSE_GAP_S
                   ) -> Recording:
    """Open a recording folder as ``layout`` (``"auto"`` detects it); ``K`` (3, 3) overrides stored intrinsics and
    is required for TUM."""
    path = Path(path)
    if layout == "auto":
        layout = detect_layout(path)
    if layout == "tum":
        return open_tum(path, K, tolerance_s, max_pose_gap_s)
    if layout == "sequence":
        return open_sequence(path, K)
    raise RecordingError(f"--format {layout}: not supported yet (supported: auto, {', '.join(LAYOUTS)})")


def open_tum(path: Path, K: np.ndarray | None, tolerance_s: float = DEFAULT_TOLERANCE_S,
             max_pose_gap_s: float = DEFAULT_MAX_POSE_GAP_S) -> Recording:
    """A TUM RGB-D folder (module docstring) as a :class:`Recording`; ``K`` (3, 3) is required."""
    path = Path(path)
    for name in ("rgb.txt", "depth.txt"):
        if not (path / name).is_file():
            raise RecordingError(f"{path / name}: missing (a TUM RGB-D recording lists its images there)")
    if K is None:
        raise RecordingError(f"{path}: a TUM RGB-D folder does not store intrinsics; pass --intrinsics "
                             "fr1|fr2|fr3|ros|fx,fy,cx,cy|FILE")
    gt_path = path / "groundtruth.txt"
    if not gt_path.is_file():
        raise RecordingError(f"{gt_path}: missing; reconstruction needs camera poses ('timestamp tx ty tz qx qy qz "
                             "qw', camera-to-world); recordings without poses are not supported yet (pose "
                             "estimation comes later)")
    rgb, depth = read_list(path / "rgb.txt"), read_list(path / "depth.txt")
    for name, rows in (("depth.txt", depth), ("rgb.txt", rgb)):
        if not rows:
            raise RecordingError(f"{path / name}: no images listed (empty recording)")
    gt_t, gt_T = read_groundtruth(gt_path)
    if not len(gt_t):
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
    poses = interpolate_poses(gt_t, gt_T, [t for t, _ in depth], max_pose_gap_s)
    kept, skipped = [], []
    for i, (t, f) in enumerate(depth):
        if i not in pairs:
            skipped.append({"stem": Path(f).stem, "reason": "no_rgb",
                            "detail": f"{f}: no rgb.txt image within {tolerance_s} s"})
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
        return Frame(stem, c[..., ::-1].copy(), d, K.copy(), T.copy(), None, t)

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
        with np.load(p) as z:
            data = {k: z[k] for k in z.files}
        for key in ("depth", "K", "world_from_camera"):
            if key not in data:
                raise RecordingError(f"{p}: missing field '{key}' (have {sorted(data)})")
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
