"""Camera poses for a recording that has none: Open3D's dense RGB-D odometry, frame to keyframe.

Each frame is registered to the current keyframe with :func:`open3d.pipelines.odometry.compute_rgbd_odometry`
and the hybrid Jacobian (photometric and geometric terms, Steinbruecker et al. 2011 and Park et al. 2017), started
from the motion of the previous frame (constant velocity), and, where that fails, from the keyframe's pose. The
keyframe moves on to the current frame once the camera has turned or moved far enough from it
(``keyframe_deg``, ``keyframe_m``): registering to a fixed keyframe instead of the previous frame accumulates one
error per keyframe instead of one per frame. ``keyframe_deg=0`` registers every frame to the one before.

A frame is **skipped** (its pose is None, the reason recorded) when it has too little valid depth
(``"no_depth"``), when Open3D reports failure (``"odometry_failed"``: too few correspondences), or when the motion it
gives since the keyframe is implausible for one step (``"implausible_motion"``, over ``max_step_m`` or
``max_step_deg`` times the frames since the keyframe). The next frame is registered to the same keyframe.

Conventions: Open3D's pinhole camera has the axes of :mod:`xsection_toolkit.dataset_spec.camera` (x right, y down,
z forward, OpenCV) and the same pixel centres (pixel column ``u`` back-projects to ``x = (u - cx) z / fx``), so
no axis conversion is needed; ``compute_rgbd_odometry(source, target)`` returns ``target_from_source``. Poses are
``world_from_camera`` (4, 4) float64 in metres, the world being the first tracked frame's camera unless an
``anchor`` pose is given for it.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field, replace
from typing import Iterable

import numpy as np

from xsection_toolkit.dataset_spec.camera import check_intrinsics, invert_rigid

METHOD = "open3d.pipelines.odometry.compute_rgbd_odometry (hybrid Jacobian), frame to keyframe"
MIN_DEPTH_FRACTION = 0.02  # below this share of valid depth pixels a frame holds too little to register
DEFAULT_DEPTH_MAX_M = 4.0  # Open3D's default; past it consumer sensors' depth is too noisy to help
DEFAULT_DEPTH_DIFF_M = 0.03  # Open3D's default correspondence gate on depth
DEFAULT_KEYFRAME_DEG = 10.0
DEFAULT_KEYFRAME_M = 0.10
DEFAULT_MAX_STEP_M = 0.25  # per frame: a hand-held or robot camera at 30 Hz moves far less
DEFAULT_MAX_STEP_DEG = 30.0


class OdometryError(ValueError):
    """Frames that odometry cannot be run on (mismatched sizes or intrinsics); the message names the frame."""


@dataclass
class OdometryResult:
    """Estimated camera poses of a frame list.

    Attributes
    ----------
    poses : list of (4, 4) float64 or None
        ``world_from_camera`` per input frame, metres; None for a skipped frame.
    skipped : list of dict
        ``{"index", "reason", "detail"}`` per skipped frame (reasons: module docstring).
    keyframes : list of int
        Indices of the frames that served as keyframes.
    settings : dict
        The parameters used.
    seconds : float
        Wall time.
    """

    poses: list
    skipped: list = field(default_factory=list)
    keyframes: list = field(default_factory=list)
    settings: dict = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def tracked(self) -> int:
        """Frames with a pose."""
        return sum(p is not None for p in self.poses)


def rotation_deg(R: np.ndarray) -> float:
    """Angle in degrees of the (3, 3) rotation ``R``."""
    return math.degrees(math.acos(float(np.clip((np.trace(R[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))))


def estimate_poses(frames: Iterable, anchor: np.ndarray | None = None, depth_max_m: float = DEFAULT_DEPTH_MAX_M,
                   depth_diff_m: float = DEFAULT_DEPTH_DIFF_M, keyframe_deg: float = DEFAULT_KEYFRAME_DEG,
                   keyframe_m: float = DEFAULT_KEYFRAME_M, max_step_m: float = DEFAULT_MAX_STEP_M,
                   max_step_deg: float = DEFAULT_MAX_STEP_DEG, total: int | None = None,
                   progress: bool = True) -> OdometryResult:
    """``world_from_camera`` of every frame by RGB-D odometry (module docstring).

    Parameters
    ----------
    frames : iterable of (rgb, depth_m, K)
        ``rgb`` (H, W, 3) uint8 or None (the photometric term then has no gradient and the depth alone
        registers), ``depth_m`` (H, W) float32 planar metres (0 = none), ``K`` (3, 3) float64 px, the same for
        every frame. Read one at a time: only the keyframe is kept.
    anchor : (4, 4) float64 or None
        The first tracked frame's pose; None: the identity (the world is that camera's frame).
    depth_max_m, depth_diff_m : float
        Depth beyond ``depth_max_m`` is ignored; correspondences further apart in depth than ``depth_diff_m`` are
        rejected (metres).
    keyframe_deg, keyframe_m : float
        Motion from the keyframe after which the current frame becomes the keyframe.
    max_step_m, max_step_deg : float
        Largest plausible motion per frame.
    total : int or None
        Number of frames, for the progress bar.

    Returns
    -------
    OdometryResult
    """
    try:
        import open3d as o3d
    except Exception as exc:  # noqa: BLE001 - ImportError, or OSError for a shared library Open3D needs
        raise OdometryError(f"pose estimation needs Open3D ({type(exc).__name__}: {exc}); install it with "
                            "pip install -e '.[recordings]'") from None
    from tqdm import tqdm

    odo = o3d.pipelines.odometry
    option = odo.OdometryOption(depth_diff_max=float(depth_diff_m), depth_min=0.0, depth_max=float(depth_max_m))
    jacobian = odo.RGBDOdometryJacobianFromHybridTerm()
    anchor = np.eye(4) if anchor is None else np.asarray(anchor, np.float64)
    settings = {"method": METHOD, "depth_max_m": depth_max_m, "depth_diff_m": depth_diff_m,
                "keyframe_deg": keyframe_deg, "keyframe_m": keyframe_m, "max_step_m": max_step_m,
                "max_step_deg": max_step_deg, "open3d": o3d.__version__}
    result = OdometryResult([], settings=settings)
    t0 = time.perf_counter()
    key = None  # (index, RGBDImage, world_from_camera)
    intrinsic, shape, K0 = None, None, None
    last_pose, velocity = None, np.eye(4)  # velocity: prev_from_current of the last tracked step
    last_index = None
    for i, (rgb, depth, K) in enumerate(tqdm(frames, total=total, unit="frame", desc="odometry",
                                             disable=not progress, file=sys.stderr)):
        depth = np.asarray(depth, np.float32)
        K = np.asarray(K, np.float64)
        if intrinsic is None:
            check_intrinsics(K, depth.shape[1], depth.shape[0], where=f"odometry: frame {i}")
            if abs(K[0, 1]) > 1e-9:
                raise OdometryError(f"odometry: frame {i}: K has skew {K[0, 1]}; Open3D's pinhole model has none")
            intrinsic = o3d.camera.PinholeCameraIntrinsic(depth.shape[1], depth.shape[0], K[0, 0], K[1, 1],
                                                          K[0, 2], K[1, 2])
            shape, K0 = depth.shape, K
        elif depth.shape != shape or not np.allclose(K, K0):
            raise OdometryError(f"odometry: frame {i}: size {depth.shape} / K differ from the first frame's "
                                f"{shape}; one camera per recording")
        valid = np.isfinite(depth) & (depth > 0) & (depth < depth_max_m)
        if valid.mean() < MIN_DEPTH_FRACTION:
            result.poses.append(None)
            result.skipped.append({"index": i, "reason": "no_depth",
                                   "detail": f"{100 * valid.mean():.1f}% valid depth pixels (< "
                                             f"{100 * MIN_DEPTH_FRACTION:.0f}%)"})
            continue
        image = _rgbd(o3d, rgb, np.where(valid, depth, 0).astype(np.float32), depth_max_m)
        if key is None:
            key = (i, image, anchor.copy())
            result.poses.append(anchor.copy())
            result.keyframes.append(i)
            last_pose, last_index = anchor.copy(), i
            continue
        key_index, key_image, key_pose = key
        gap = i - last_index
        # Start from the constant-velocity guess of this frame relative to the keyframe; the keyframe's own pose
        # (no motion) is the fallback start.
        guess_world = last_pose @ np.linalg.matrix_power(velocity, gap)
        starts = [invert_rigid(key_pose) @ guess_world, np.eye(4)]
        pose, why = None, None
        for start in starts:
            ok, key_from_cur, _ = odo.compute_rgbd_odometry(image, key_image, intrinsic, start, jacobian, option)
            if not ok:
                why = {"reason": "odometry_failed", "detail": f"Open3D found too few correspondences with "
                                                             f"keyframe {key_index}"}
                continue
            key_from_cur = _orthonormal(key_from_cur)
            steps = i - key_index
            moved, turned = float(np.linalg.norm(key_from_cur[:3, 3])), rotation_deg(key_from_cur)
            if moved > max_step_m * steps or turned > max_step_deg * steps:
                why = {"reason": "implausible_motion",
                       "detail": f"{moved:.3f} m / {turned:.1f} deg from keyframe {key_index} in {steps} frames"}
                continue
            pose, why = key_pose @ key_from_cur, None
            break
        if pose is None:
            result.poses.append(None)
            result.skipped.append({"index": i, **why})
            continue
        result.poses.append(pose)
        velocity = _root(invert_rigid(last_pose) @ pose, gap)
        last_pose, last_index = pose, i
        rel = invert_rigid(key_pose) @ pose
        if rotation_deg(rel) >= keyframe_deg or np.linalg.norm(rel[:3, 3]) >= keyframe_m:
            key = (i, image, pose)
            result.keyframes.append(i)
    result.seconds = time.perf_counter() - t0
    return result


def _rgbd(o3d, rgb, depth, depth_max_m):
    """Open3D RGBDImage of (H, W, 3) uint8 ``rgb`` (or a constant grey where None) and (H, W) float32 m depth."""
    if rgb is None:
        rgb = np.full((*depth.shape, 3), 128, np.uint8)
    rgb = np.ascontiguousarray(np.asarray(rgb)[..., :3], dtype=np.uint8)
    if rgb.shape[:2] != depth.shape:
        raise OdometryError(f"odometry: colour {rgb.shape[:2]} and depth {depth.shape} sizes differ")
    return o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(rgb), o3d.geometry.Image(np.ascontiguousarray(depth)), depth_scale=1.0,
        depth_trunc=float(depth_max_m), convert_rgb_to_intensity=True)


def _orthonormal(T: np.ndarray) -> np.ndarray:
    """(4, 4) ``T`` with its rotation block replaced by the nearest rotation: Open3D's solution is orthonormal
    only to a few 1e-4, which composing hundreds of them would grow into a scale."""
    from scipy.spatial.transform import Rotation

    out = np.array(T, np.float64)
    out[:3, :3] = Rotation.from_matrix(out[:3, :3]).as_matrix()
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def _root(T: np.ndarray, n: int) -> np.ndarray:
    """(4, 4) rigid motion whose ``n``-th power is about ``T`` (the per-frame motion over a gap of ``n``)."""
    if n == 1:
        return T
    from scipy.spatial.transform import Rotation

    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(Rotation.from_matrix(T[:3, :3]).as_rotvec() / n).as_matrix()
    out[:3, 3] = T[:3, 3] / n
    return out


def trajectory_errors(estimated, truth) -> dict:
    """Drift and absolute trajectory error of ``estimated`` against ``truth`` poses.

    Parameters
    ----------
    estimated, truth : sequence of (4, 4) float64
        ``world_from_camera`` of the same frames (metres), in time order; the worlds may differ.

    Returns
    -------
    dict
        ``frames``; ``path_length_m`` of the true trajectory; ``final_translation_error_m`` and
        ``final_rotation_error_deg``: the last frame's error once the estimate is anchored at the first frame's
        true pose (the drift); ``ate_rmse_m``: root mean square position error after the rigid alignment of the
        positions that minimises it (Horn 1987; no scale), the TUM benchmark's ATE (Sturm et al. 2012);
        ``rpe_translation_m`` / ``rpe_rotation_deg``: mean error of the frame-to-frame motion.
    """
    from scipy.spatial.transform import Rotation

    E, G = np.asarray(estimated, np.float64), np.asarray(truth, np.float64)
    if E.shape != G.shape or E.ndim != 3 or len(E) < 1:
        raise ValueError(f"trajectory_errors: {E.shape} and {G.shape} poses; need the same N >= 1 (N, 4, 4)")
    anchored = G[0] @ invert_rigid(E[0]) @ E
    last = invert_rigid(G[-1]) @ anchored[-1]
    pe, pg = E[:, :3, 3], G[:, :3, 3]
    if len(E) >= 3:
        ce, cg = pe.mean(0), pg.mean(0)
        R, _ = Rotation.align_vectors(pg - cg, pe - ce)
        aligned = R.apply(pe - ce) + cg
    else:
        aligned = anchored[:, :3, 3]
    rpe_t, rpe_r = [], []
    for k in range(1, len(E)):
        d = invert_rigid(invert_rigid(G[k - 1]) @ G[k]) @ (invert_rigid(E[k - 1]) @ E[k])
        rpe_t.append(float(np.linalg.norm(d[:3, 3])))
        rpe_r.append(rotation_deg(d))
    return {"frames": int(len(E)), "path_length_m": float(np.linalg.norm(np.diff(pg, axis=0), axis=1).sum()),
            "final_translation_error_m": float(np.linalg.norm(last[:3, 3])),
            "final_rotation_error_deg": rotation_deg(last),
            "ate_rmse_m": float(np.sqrt(np.mean(np.sum((aligned - pg) ** 2, axis=1)))),
            "rpe_translation_m": float(np.mean(rpe_t)) if rpe_t else 0.0,
            "rpe_rotation_deg": float(np.mean(rpe_r)) if rpe_r else 0.0}


def with_estimated_poses(rec, indices, mode: str, progress: bool = True, **options):
    """A copy of the recording ``rec`` whose frames ``indices`` carry estimated poses, and the report's
    ``poses`` entry.

    Parameters
    ----------
    rec : :class:`~xsection_toolkit.dataset_spec.recordings.Recording`
    indices : list of int
        The frames to track, in time order; the others get no pose.
    mode : str
        What was asked (``"estimate"`` or ``"auto"``), for the report.
    options
        :func:`estimate_poses` parameters.

    Returns
    -------
    (Recording, dict)
        The recording (frames read through ``rec``; a skipped frame's ``world_from_camera`` is None) and
        ``{"source": "estimated", "method", "mode", "world", "tracked", "skipped": [{"stem", "reason",
        "detail"}], "keyframes", "settings", "seconds", "errors_against_recording"}``; the world is the first
        tracked frame's recorded pose where the recording has one (the errors then compare against its poses),
        else that frame's camera.
    """
    indices = list(indices)
    first = rec.frame(indices[0]) if indices else None
    recorded = {}

    def frames():
        for n, i in enumerate(indices):
            f = first if n == 0 else rec.frame(i)
            if f.world_from_camera is not None:
                recorded[i] = f.world_from_camera
            yield f.rgb, f.depth_m, f.K

    anchor = None if first is None else first.world_from_camera
    result = estimate_poses(frames(), anchor=anchor, total=len(indices), progress=progress, **options)
    poses = {i: p for i, p in zip(indices, result.poses) if p is not None}
    tracked_with_truth = [i for i in indices if i in poses and i in recorded]
    errors = None
    if anchor is not None and len(tracked_with_truth) >= 2:
        errors = trajectory_errors([poses[i] for i in tracked_with_truth], [recorded[i] for i in tracked_with_truth])
    info = {"source": "estimated", "method": METHOD, "mode": mode,
            "world": "the recording's world (anchored at the first frame's recorded pose)" if anchor is not None
            else f"the camera frame of the first tracked frame ({rec.stems[indices[0]] if indices else None})",
            "tracked": result.tracked, "of": len(indices),
            "skipped": [{"stem": rec.stems[indices[s["index"]]], "reason": s["reason"], "detail": s["detail"]}
                        for s in result.skipped],
            "keyframes": [rec.stems[indices[k]] for k in result.keyframes], "settings": result.settings,
            "seconds": result.seconds, "errors_against_recording": errors}
    loader = rec.loader

    def load(i: int):
        return replace(loader(i), world_from_camera=poses.get(i))

    return replace(rec, loader=load), info
