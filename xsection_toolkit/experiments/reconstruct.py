"""Reconstruct the objects of an RGB-D recording with the paper's thickness-enhanced TSDF fusion.

``xsection reconstruct RECORDING --out DIR`` reads a TUM RGB-D folder, a BOP scene, a YCB-Video video, a Voxlets
scene or a sequence of ``xsection tabletop`` (:mod:`xsection_toolkit.dataset_spec.recordings`,
:mod:`xsection_toolkit.pipelines.ycbv_recording`), keeps each frame's object pixels (instance masks), fuses their
depth with per-pixel thickness (``--predictions``, ``--checkpoint``) or depth only (``--no-thickness``: DF) into one
TSDF volume in the world frame, and writes:

- ``mesh.ply``: the fused surface (world frame, metres);
- ``volume.npz``: ``tsdf``, ``weight`` (nx, ny, nz) float32, ``occupancy`` (nx, ny, nz) bool under ``--rule``,
  ``origin`` (3,) float64 m (the grid's minimum corner; voxel centres at ``origin + (index + 0.5) * voxel_size``),
  ``voxel_size`` and ``truncation`` (m);
- ``thickness/<stem>.npz`` per fused frame (not with ``--no-thickness``): ``thickness`` (H, W) float32 m (0 off the
  masks), ``instance`` (H, W) int32 (the mask used), ``ids`` (M,) int32 (its instances);
- ``report.json``: frames used and skipped (with the reason), settings, wall time per stage, and, where the
  recording has ground truth, IoU / precision / recall of the occupancy (``metrics``): against the solid
  voxelisation of its objects on the same grid (a rendered sequence, BOP with models and world poses, YCB-Video
  with models; as ``xsection fuse`` computes them) with the distance of the mesh's vertices to the true surfaces,
  or on the ground truth's own voxels inside its evaluation region (Voxlets). With thickness, ``metrics["df"]``
  holds the same figures for depth-only fusion (DF) of the same frames on the same grid;
- ``preview.png``: a few frames with their masks and thickness, and the mesh from above, the front and the side.

Everything is written into a temporary folder beside ``DIR`` that replaces it at the end, so ``DIR`` is complete
or absent. Masks (``--masks DIR``): one single-channel 8- or 16-bit PNG per frame named ``<stem>.png`` after the
frame's RGB image stem; 0 is background, every other value one instance. Predictions (``--predictions DIR``): one
``<stem>.npz`` per frame with ``thickness`` (H, W) float32 m, as ``xsection predict`` writes (``thickness_sigma``,
where present, is used as in ``xsection fuse``). Both are paired with frames by stem, never by position.
``--masks maskrcnn``: instances of Mask R-CNN on the colour images (:mod:`xsection_toolkit.trainer.detector`,
weights from ``--detector-weights``). Poses (``--poses``): where the recording has none they are estimated by RGB-D
odometry (:mod:`xsection_toolkit.fusion.odometry`), and ``report.json``'s ``poses`` says so and how.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from collections import Counter
from pathlib import Path

import cv2
import numpy as np

from xsection_toolkit.dataset_spec import recordings
from xsection_toolkit.dataset_spec.camera import backproject, transform_points
from xsection_toolkit.dataset_spec.files import temporary_path
from xsection_toolkit.dataset_spec.npz import NpzError, read_npz
from xsection_toolkit.fusion import TSDFVolume, VoxelGrid, occupancy_metrics, voxelize_meshes

BOUNDS_PERCENTILES = (0.5, 99.5)  # robust to stray depth (flying pixels at mask edges) yet keeps nearly all points
POINTS_PER_FRAME = 20000  # subsample for the bounds fit: percentiles need no more
PREVIEW_FRAMES = 3
WORK_DIR = "thickness"
POSE_MODES = ("auto", "estimate", "recording")


class ReconstructError(ValueError):
    """Bad input to ``xsection reconstruct``; the message names the file and the field."""


def reconstruct(recording: Path, out: Path, layout: str = "auto", intrinsics: str | None = None,
                masks: str = "labels", predictions: Path | None = None, no_thickness: bool = False,
                checkpoint: Path | None = None, device: str = "cpu", frames: int | None = None, stride: int = 1,
                voxel_size: float = 0.004, truncation_voxels: float = 2.0, bounds=None, rule: str = "paper",
                strict: bool = False, tolerance_s: float = recordings.DEFAULT_TOLERANCE_S,
                max_pose_gap_s: float = recordings.DEFAULT_MAX_POSE_GAP_S, overwrite: bool = False,
                progress: bool = True, poses: str = "auto", detector_weights: Path | None = None,
                score_threshold: float = 0.5) -> dict:
    """Fuse ``recording`` into ``out`` (module docstring); returns the report (as written to ``report.json``).

    Parameters
    ----------
    recording, out : Path
        The recording folder; the output folder (replaced only with ``overwrite``).
    layout : ``"auto"`` or one of ``recordings.LAYOUTS`` (``"tum"``, ``"bop"``, ``"ycbv"``, ``"voxlets"``,
        ``"sequence"``).
    intrinsics : str or None
        :func:`~xsection_toolkit.dataset_spec.recordings.parse_intrinsics` spec; required for TUM.
    masks : ``"labels"`` (the recording's instance labels) or a folder of ``<stem>.png``.
    predictions, no_thickness, checkpoint
        The thickness source: exactly one.
    frames, stride : int
        Every ``stride``-th frame of the recording, at most ``frames`` of them.
    voxel_size : float
        Metres; the truncation is ``truncation_voxels * voxel_size``.
    bounds : (6,) float or None
        ``xmin ymin zmin xmax ymax zmax`` metres (world); None: fitted to the masked depth's back-projected points
        (and their thickness's back points), robust percentiles, padded.
    rule : ``"paper"`` or ``"inside"``: the occupancy rule of :meth:`TSDFVolume.occupancy`.
    strict : bool
        A frame without a mask or prediction file is an error instead of skipped.
    poses : ``"auto"`` (estimate them when the recording's first selected frame has none), ``"estimate"``
        (always: :mod:`xsection_toolkit.fusion.odometry`; anchored at the recording's first pose where it has one)
        or ``"recording"`` (the recording's own; frames without one are skipped).
    detector_weights, score_threshold
        With ``masks="maskrcnn"``: the Mask R-CNN weights file (:mod:`xsection_toolkit.trainer.detector`) and the
        detection score above which an instance is kept.
    """
    timings = {}
    t0 = time.perf_counter()
    recording, out = Path(recording), Path(out)
    sources = [predictions is not None, bool(no_thickness), checkpoint is not None]
    if sum(sources) != 1:
        raise ReconstructError("thickness: give exactly one of --predictions DIR, --checkpoint CKPT or --no-thickness")
    if stride < 1 or (frames is not None and frames < 1):
        raise ReconstructError(f"--stride {stride} / --frames {frames}: must be at least 1")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise ReconstructError(f"--out {out}: exists and is not empty; pass --overwrite to replace it")
    K = recordings.parse_intrinsics(intrinsics) if intrinsics else None
    if poses not in POSE_MODES:
        raise ReconstructError(f"--poses {poses}: expected one of {', '.join(POSE_MODES)}")
    rec = recordings.open_recording(recording, layout, K, tolerance_s, max_pose_gap_s,
                                    poses_required=poses == "recording", readers={"ycbv": _open_ycbv})
    mask_dir = None if masks == "labels" else _detector(detector_weights, score_threshold, device) \
        if masks == "maskrcnn" else Path(masks)
    if mask_dir is None and not rec.has_labels:
        raise ReconstructError(f"{recording}: a {rec.layout} recording has no instance labels; pass --masks DIR (one "
                               "8- or 16-bit PNG per frame named <rgb stem>.png, 0 = background)")
    if isinstance(mask_dir, Path) and not mask_dir.is_dir():
        raise ReconstructError(f"--masks {mask_dir}: no such folder")
    if predictions is not None and not Path(predictions).is_dir():
        raise ReconstructError(f"--predictions {predictions}: no such folder")
    selected = list(range(0, len(rec), stride))[:frames]
    timings["open_s"] = time.perf_counter() - t0
    pose_info = {"source": "recording"}
    if selected and (poses == "estimate" or poses == "auto" and rec.frame(selected[0]).world_from_camera is None):
        from xsection_toolkit.fusion.odometry import with_estimated_poses

        t = time.perf_counter()
        rec, pose_info = with_estimated_poses(rec, selected, poses, progress=progress)
        timings["poses_s"] = time.perf_counter() - t

    tmp = temporary_path(out)
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / WORK_DIR).mkdir(parents=True)
    try:
        report = _run(rec, selected, tmp, mask_dir, predictions, checkpoint, device, voxel_size, truncation_voxels,
                      bounds, rule, strict, progress, timings, masks, pose_info)
        if no_thickness:
            shutil.rmtree(tmp / WORK_DIR)
        _replace(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return report


def _run(rec, selected, tmp, mask_dir, predictions, checkpoint, device, voxel_size, truncation_voxels, bounds,
         rule, strict, progress, timings, masks_arg, pose_info=None) -> dict:
    from tqdm import tqdm

    skipped = [dict(s) for s in rec.skipped]
    predict = _predictor(checkpoint, device) if checkpoint is not None else None
    rng = np.random.default_rng(0)
    used, points, previews = [], [], []
    t = time.perf_counter()
    for i in tqdm(selected, unit="frame", desc="masks+thickness", disable=not progress, file=sys.stderr):
        frame = rec.frame(i)
        if frame.world_from_camera is None:
            why = {s["stem"]: s for s in (pose_info or {}).get("skipped", [])}.get(frame.stem)
            skipped.append({"stem": frame.stem, "reason": "no_pose",
                            "detail": f"pose estimation: {why['reason']}: {why['detail']}" if why else "no camera pose"})
            continue
        labels, why = _labels(frame, mask_dir, strict)
        if labels is None:
            skipped.append({"stem": frame.stem, **why})
            continue
        mask = labels > 0
        thickness, sigma, why = _thickness(frame, mask, labels, predictions, predict, strict)
        if why:
            skipped.append({"stem": frame.stem, **why})
            continue
        arrays = {"thickness": thickness, "instance": labels,
                  "ids": np.array(sorted(int(v) for v in np.unique(labels) if v), np.int32)}
        if sigma is not None:
            arrays["thickness_sigma"] = sigma
        np.savez_compressed(tmp / WORK_DIR / f"{frame.stem}.npz", **arrays)
        used.append(i)
        if bounds is None:
            points.append(_object_points(frame, mask, thickness, rng))
        if len(previews) < PREVIEW_FRAMES:
            previews.append((frame, labels, thickness))
    timings["masks_thickness_s"] = time.perf_counter() - t
    counts = Counter(s["reason"] for s in skipped)
    if not used:
        raise ReconstructError(f"{rec.path}: no frame left to fuse ({len(selected)} selected; skipped: "
                               f"{dict(counts) or 'none'}); see the masks, predictions and poses")

    tau = truncation_voxels * voxel_size
    bmin, bmax = _bounds(points, tau) if bounds is None else (np.array(bounds[:3], float), np.array(bounds[3:], float))
    vol = TSDFVolume(bmin, bmax, voxel_size, tau, warn_outside=1.01 if bounds is None else 0.9)
    # With ground truth and thickness, DF on the same frames and grid too: the report compares the two.
    with_thickness = predictions is not None or checkpoint is not None
    df_vol = TSDFVolume(bmin, bmax, voxel_size, tau, warn_outside=1.01 if bounds is None else 0.9) \
        if rec.ground_truth and with_thickness else None
    t = time.perf_counter()
    for i in tqdm(used, unit="frame", desc="fusing", disable=not progress, file=sys.stderr):
        frame = rec.frame(i)
        with np.load(tmp / WORK_DIR / f"{frame.stem}.npz") as z:
            labels = z["instance"]
            thick = z["thickness"] if predictions is not None or checkpoint is not None else None
            sigma = z["thickness_sigma"] if "thickness_sigma" in z.files else None
        vol.integrate(frame.depth_m, frame.K, frame.world_from_camera, thickness_m=thick, mask=labels > 0,
                      thickness_sigma_m=sigma)
        if df_vol is not None:
            df_vol.integrate(frame.depth_m, frame.K, frame.world_from_camera, mask=labels > 0)
    timings["fuse_s"] = time.perf_counter() - t

    t = time.perf_counter()
    mesh = None
    try:
        mesh = vol.extract_mesh()
        mesh.export(tmp / "mesh.ply")
    except ValueError:
        pass  # nothing observed: no surface to write; the report says so
    timings["mesh_s"] = time.perf_counter() - t
    t = time.perf_counter()
    occupancy = vol.occupancy(rule)
    with open(tmp / "volume.npz", "wb") as fh:
        np.savez_compressed(fh, tsdf=np.ascontiguousarray(vol.tsdf), weight=np.ascontiguousarray(vol.weight),
                            occupancy=occupancy, origin=vol.grid.origin, voxel_size=np.float64(vol.grid.voxel_size),
                            truncation=np.float64(tau), rule=np.str_(rule))
    timings["write_volume_s"] = time.perf_counter() - t
    t = time.perf_counter()
    metrics = _metrics(rec.ground_truth, vol, occupancy, mesh) if rec.ground_truth else None
    if metrics is not None:
        metrics["method"] = "thickness" if with_thickness else "df"
        if df_vol is not None:
            metrics["df"] = _metrics(rec.ground_truth, df_vol, df_vol.occupancy(rule), None)
    timings["metrics_s"] = time.perf_counter() - t
    t = time.perf_counter()
    _preview(tmp / "preview.png", previews, mesh)
    timings["preview_s"] = time.perf_counter() - t

    source = ("predictions " + str(predictions) if predictions is not None else
              f"checkpoint {checkpoint}" if checkpoint is not None else "none (depth only: DF)")
    report = {
        "recording": str(rec.path), "layout": rec.layout,
        "frames": {"in_recording": len(rec) + len(rec.skipped), "selected": len(selected), "used": len(used),
                   "used_stems": [rec.stems[i] for i in used], "skipped": skipped,
                   "skipped_by_reason": dict(counts)},
        "masks": masks_arg, "thickness": source, "poses": pose_info,
        "settings": {"voxel_size_m": vol.grid.voxel_size, "truncation_m": tau, "rule": rule,
                     "bounds_min_m": vol.grid.bounds_min.tolist(), "bounds_max_m": vol.grid.bounds_max.tolist(),
                     "bounds": "fitted" if bounds is None else "given", "grid_shape": list(vol.grid.shape)},
        "mesh": None if mesh is None else {"vertices": len(mesh.vertices), "faces": len(mesh.faces)},
        "metrics": metrics, "timings_s": timings,
    }
    (tmp / "report.json").write_text(json.dumps(report, indent=2, default=float) + "\n")
    return report


def _labels(frame, mask_dir, strict):
    """(labels (H, W) int32 or None, skip record): the frame's instance mask from its labels or ``mask_dir`` (a
    folder, or a detector: a callable of the frame)."""
    if callable(mask_dir):
        if frame.rgb is None:
            raise ReconstructError(f"frame {frame.stem}: --masks maskrcnn needs colour images; this frame has none")
        labels = mask_dir(frame.rgb).astype(np.int32)
        return (labels, None) if np.any(labels > 0) else (None, {"reason": "empty_mask", "detail": "no detection"})
    if mask_dir is None:
        if frame.labels is None and frame.labels_missing:  # the recording's mask file of this frame is missing
            if strict:
                raise ReconstructError(f"{frame.labels_missing} (--strict)")
            return None, {"reason": "no_mask", "detail": frame.labels_missing}
        if frame.labels is None:
            raise ReconstructError(f"frame {frame.stem}: no instance labels in the recording; pass --masks DIR")
        labels = frame.labels.astype(np.int32)
    else:
        path = mask_dir / f"{frame.stem}.png"
        if not path.is_file():
            if strict:
                raise ReconstructError(f"{path}: missing (mask of frame {frame.stem}; --strict)")
            return None, {"reason": "no_mask", "detail": f"{path}: missing"}
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.ndim != 2 or raw.dtype not in (np.uint8, np.uint16):
            got = "unreadable" if raw is None else f"{raw.dtype} with shape {raw.shape}"
            raise ReconstructError(f"{path}: a mask must be a single-channel 8- or 16-bit PNG, got {got}")
        labels = raw.astype(np.int32)
    if labels.shape != frame.depth_m.shape:
        raise ReconstructError(f"mask of frame {frame.stem}: shape {labels.shape} differs from its depth "
                               f"{frame.depth_m.shape}")
    if not np.any(labels > 0):
        return None, {"reason": "empty_mask", "detail": "no instance pixel"}
    return labels, None


def _thickness(frame, mask, labels, predictions, predict, strict):
    """(thickness (H, W) float32 m, sigma or None, skip record or None) for one frame."""
    zeros = np.zeros(mask.shape, np.float32)
    if predict is not None:
        t, s = predict(frame, labels)
        return np.where(mask, t, 0).astype(np.float32), None if s is None else np.where(mask, s, 0).astype(np.float32), None
    if predictions is None:
        return zeros, None, None
    path = Path(predictions) / f"{frame.stem}.npz"
    if not path.is_file():
        if strict:
            raise ReconstructError(f"{path}: missing (thickness of frame {frame.stem}; --strict)")
        return None, None, {"reason": "no_prediction", "detail": f"{path}: missing"}
    try:
        z = read_npz(path, ("thickness",), what="prediction")
    except NpzError as exc:
        raise ReconstructError(str(exc)) from None
    t, s = z["thickness"], z.get("thickness_sigma")
    for name, a in (("thickness", t), ("thickness_sigma", s)):
        if a is None:
            continue
        if a.shape != mask.shape:
            raise ReconstructError(f"{path}: field '{name}' has shape {a.shape}, the frame's depth {mask.shape}")
        if not np.all(np.isfinite(a[mask])) or np.any(a[mask] < 0):
            raise ReconstructError(f"{path}: field '{name}' has negative or non-finite values inside the mask")
    t = np.where(mask, t, 0).astype(np.float32)
    return t, None if s is None else np.where(mask, s, 0).astype(np.float32), None


def _detector(weights, score_threshold, device):
    """``segment(rgb) -> (H, W) uint16`` instances of Mask R-CNN with ``weights`` (torch loaded here)."""
    if not 0.0 <= float(score_threshold) < 1.0:
        raise ReconstructError(f"--score-threshold {score_threshold}: must lie in [0, 1)")
    from xsection_toolkit.trainer.detector import load_detector, segmenter
    from xsection_toolkit.trainer.train import pick_device

    device = pick_device(device)
    return segmenter(load_detector(weights, device), device, score_threshold)


def _predictor(checkpoint, device):
    """``predict(frame, labels) -> (thickness, sigma or None)`` with a trainer checkpoint (torch loaded here)."""
    from xsection_toolkit.trainer.checkpoint import load_model
    from xsection_toolkit.trainer.predict import masks_from_instance, predict_frame
    from xsection_toolkit.trainer.train import pick_device

    device = pick_device(device)
    model, ckpt = load_model(checkpoint, device)
    norm = bool(ckpt.get("config", {}).get("imagenet_norm", False))
    margin = float(ckpt.get("crop_margin", 1.0))

    def predict(frame, labels):
        p = predict_frame(model, frame.rgb, frame.depth_m, masks_from_instance(labels), device=device,
                          imagenet_norm=norm, margin=margin, K=frame.K)
        return p.thickness, p.sigma

    return predict


def _object_points(frame, mask, thickness, rng) -> np.ndarray:
    """(N, 3) world points of the masked depth and of its thickness's back surface, subsampled."""
    valid = mask & (frame.depth_m > 0)
    idx = np.flatnonzero(valid)
    if len(idx) > POINTS_PER_FRAME:
        idx = rng.choice(idx, POINTS_PER_FRAME, replace=False)
    rays = backproject(np.ones_like(frame.depth_m), frame.K).reshape(-1, 3)[idx]
    d = frame.depth_m.reshape(-1)[idx, None].astype(np.float64)
    t = thickness.reshape(-1)[idx, None].astype(np.float64)
    cam = np.concatenate([rays * d, (rays * (d + t))[t[:, 0] > 0]])
    return transform_points(frame.world_from_camera, cam)


def _bounds(points, tau) -> tuple[np.ndarray, np.ndarray]:
    pts = np.concatenate(points) if points else np.zeros((0, 3))
    if not len(pts):
        raise ReconstructError("--bounds: no masked depth in any fused frame to fit the bounds to; pass --bounds")
    lo, hi = np.percentile(pts, BOUNDS_PERCENTILES, axis=0)
    # The front ramp reaches tau in front of the surface; a few more voxels keep the mesh closed at the edges.
    pad = 2 * tau + 0.02 * float(np.max(hi - lo))
    return lo - pad, hi + pad


def _metrics(truth, vol, occupancy, mesh) -> dict:
    """IoU / precision / recall against the objects' solid voxelisation on ``vol``'s grid, and the mesh's
    vertex-to-surface distances (metres); or, for a voxel ground truth (Voxlets), :func:`_voxel_metrics`."""
    import trimesh

    if "voxels" in truth:
        return _voxel_metrics(truth["voxels"], vol, occupancy)
    meshes, poses, names = [], [], []
    for o in truth["objects"]:
        m = trimesh.load(o["mesh"], force="mesh")
        m.merge_vertices(merge_tex=True, merge_norm=True)  # UV seams split vertices; solidity is geometric
        if o.get("mesh_scale", 1.0) != 1.0:  # BOP models are in millimetres
            m.apply_scale(float(o["mesh_scale"]))
        meshes.append(m)
        poses.append(np.asarray(o["world_from_object"], np.float64))
        names.append(o["name"])
    corners = np.concatenate([transform_points(T, trimesh.bounds.corners(m.bounds)) for m, T in zip(meshes, poses)])
    # Fitted bounds cover what was seen; the objects' unseen backs may lie outside. Voxelise the truth on the grid
    # grown (by whole voxels, same lattice) to hold them, so that missing them costs recall instead of vanishing.
    grid, offset = _grown_grid(vol.grid, corners)
    gt = voxelize_meshes(meshes, grid, poses, names=names)
    pred = np.zeros(grid.shape, bool)
    pred[tuple(slice(o, o + n) for o, n in zip(offset, vol.grid.shape))] = occupancy
    out = dict(occupancy_metrics(pred, gt).__dict__)
    out["objects_inside_grid"] = bool(vol.grid.contains(corners).all())
    out["gt_occupied_voxels"] = int(gt.sum())
    out["gt_grid_shape"] = list(grid.shape)
    if mesh is not None and len(mesh.vertices):
        world = trimesh.util.concatenate([m.copy().apply_transform(T) for m, T in zip(meshes, poses)])
        v = np.asarray(mesh.vertices)
        if len(v) > 20000:
            v = v[np.random.default_rng(0).choice(len(v), 20000, replace=False)]
        _, dist, _ = trimesh.proximity.closest_point(world, v)
        out["surface_distance_median_m"] = float(np.median(dist))
        out["surface_distance_p90_m"] = float(np.percentile(dist, 90))
    return out


def _voxel_metrics(truth: dict, vol, occupancy: np.ndarray) -> dict:
    """IoU / precision / recall on the ground truth's own voxels: every voxel of ``truth["region"]`` is
    predicted occupied when its centre lies in an occupied voxel of ``occupancy`` (``vol``'s grid; outside it:
    free). The same voxels as the truth's when ``vol`` shares its lattice (origin and voxel size)."""
    occupied, region = truth["occupied"], truth["region"]
    idx = np.nonzero(region)
    centres = np.asarray(truth["origin"], np.float64) + (np.stack(idx, axis=1) + 0.5) * float(truth["voxel_size"])
    inside = vol.grid.contains(centres)
    pred = np.zeros(len(centres), bool)
    at = vol.grid.index_of(centres[inside])
    pred[inside] = occupancy[at[:, 0], at[:, 1], at[:, 2]]
    out = dict(occupancy_metrics(pred, occupied[idx]).__dict__)
    same = vol.grid.voxel_size == float(truth["voxel_size"]) and np.allclose(
        (vol.grid.origin - np.asarray(truth["origin"])) / vol.grid.voxel_size,
        np.round((vol.grid.origin - np.asarray(truth["origin"])) / vol.grid.voxel_size), atol=1e-6)
    out.update(gt_occupied_voxels=int(occupied[idx].sum()), gt_region_voxels=int(len(centres)),
               gt_grid_shape=list(occupied.shape), same_lattice=bool(same), gt_source=truth.get("source"),
               gt_voxels_outside_grid=int((~inside).sum()))
    return out


def _open_ycbv(path: Path, K):
    """The YCB-Video reader (pipelines layer) for ``open_recording(readers=...)``."""
    from xsection_toolkit.pipelines.ycbv_recording import open_ycbv

    return open_ycbv(path, K)


def _grown_grid(grid: VoxelGrid, points: np.ndarray) -> tuple[VoxelGrid, np.ndarray]:
    """The smallest grid on ``grid``'s lattice holding ``grid`` and the (N, 3) world ``points`` (metres), and
    ``grid``'s (3,) int index offset inside it."""
    idx = grid.index_of(points)
    lo = np.minimum(idx.min(0), 0)
    hi = np.maximum(idx.max(0) + 1, grid.shape)
    return VoxelGrid(grid.origin + lo * grid.voxel_size, grid.voxel_size, tuple(hi - lo)), -lo


def _preview(path: Path, frames, mesh) -> None:
    """Rows of RGB + mask overlay and thickness (or depth) per frame, then the mesh from three sides."""
    from xsection_toolkit.dataset_spec import preview

    rows = []
    for frame, labels, thickness in frames:
        base = frame.rgb if frame.rgb is not None else preview.colorize(frame.depth_m)
        tiles = [preview.label(preview.instance_overlay(base, labels), f"{frame.stem} masks")]
        if np.any(thickness > 0):
            top = max(float(thickness.max()), 1e-3)
            tiles.append(preview.with_colorbar(preview.label(preview.colorize(thickness, 0.0, top), "thickness"),
                                               0.0, top))
        else:
            tiles.append(preview.label(preview.colorize(np.where(labels > 0, frame.depth_m, 0)), "masked depth"))
        rows.append(preview.hstack(tiles))
    if mesh is not None and len(mesh.faces):
        import trimesh

        # Points sampled over the faces, not the vertices: a coarse mesh's vertices alone leave gaps between them.
        points, face = trimesh.sample.sample_surface(mesh, 100000, seed=0)
        normals = np.asarray(mesh.face_normals)[face]
        rows.append(preview.hstack([preview.label(_splat(points, normals, axis), name)
                                    for axis, name in ((2, "mesh: top"), (1, "front"), (0, "side"))]))
    preview.write_png(path, preview.vstack(rows))


def _splat(v: np.ndarray, n: np.ndarray, axis: int, size: int = 240) -> np.ndarray:
    """(size, size, 3) uint8 orthographic splat of (N, 3) world points ``v`` with unit normals ``n`` seen along
    world ``-axis``, shaded by the normals (nearest point wins per pixel)."""
    u_ax, v_ax = [(0, 1), (0, 2), (1, 2)][[2, 1, 0].index(axis)]
    lo, hi = v.min(0), v.max(0)
    scale = (size - 8) / max(float(max(hi[u_ax] - lo[u_ax], hi[v_ax] - lo[v_ax])), 1e-6)
    u = np.clip(((v[:, u_ax] - lo[u_ax]) * scale + 4).astype(int), 0, size - 1)
    w = np.clip((size - 5 - (v[:, v_ax] - lo[v_ax]) * scale).astype(int), 0, size - 1)
    depth = v[:, axis]
    shade = 0.25 + 0.75 * np.abs(n[:, axis])
    img = np.full((size, size, 3), 30, np.uint8)
    order = np.argsort(depth)  # far to near along the view (the camera sits at +axis), near overwrites
    colour = (np.array([230, 200, 150])[None] * shade[:, None]).astype(np.uint8)
    for du in (0, 1):
        for dv in (0, 1):
            img[np.clip(w[order] + dv, 0, size - 1), np.clip(u[order] + du, 0, size - 1)] = colour[order]
    return img


def _replace(tmp: Path, out: Path) -> None:
    """Move the finished ``tmp`` folder to ``out`` (an existing ``out`` is moved aside first, then removed)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    old = None
    if out.exists():
        old = temporary_path(out.with_name(out.name + ".old"))
        shutil.rmtree(old, ignore_errors=True)
        out.rename(old)
    tmp.rename(out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def reconstruct_add_arguments(p) -> None:
    """Add the ``xsection reconstruct`` options to the argparse parser ``p``."""
    p.add_argument("recording", help="recording folder: TUM RGB-D (rgb.txt, depth.txt, groundtruth.txt), a BOP "
                   "scene, a YCB-Video video, a Voxlets scene or a sequence of xsection tabletop")
    p.add_argument("--out", required=True, help="output folder (mesh.ply, volume.npz, thickness/, report.json, "
                   "preview.png); written complete or not at all")
    p.add_argument("--format", default="auto", choices=("auto", *recordings.LAYOUTS),
                   help="recording layout: auto (default: detected), tum, bop (a scene or a root with one scene), "
                   "ycbv (a video folder ROOT/data/NNNN), voxlets (a scene with tsdf.dat) or sequence")
    p.add_argument("--intrinsics", help="fr1, fr2, fr3, ros (TUM's published values), fx,fy,cx,cy or a file of 4 "
                   "or 9 numbers; required for TUM, overrides a sequence's own K")
    p.add_argument("--masks", default="labels", help="'labels' (the recording's instance labels; default), "
                   "'maskrcnn' (Mask R-CNN on the colour images, class-agnostic; --detector-weights) or a folder "
                   "of <rgb stem>.png, single-channel 8- or 16-bit, 0 = background, each other value one instance")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--predictions", metavar="DIR", help="thickness per frame: DIR/<rgb stem>.npz with 'thickness' "
                     "(H,W) float32 m (xsection predict)")
    src.add_argument("--checkpoint", metavar="CKPT", help="predict thickness on the masked instances with a trainer "
                     "checkpoint")
    src.add_argument("--no-thickness", action="store_true", help="depth only (DF)")
    p.add_argument("--detector-weights", metavar="PATH", help="with --masks maskrcnn: Mask R-CNN weights (torchvision's "
                   "COCO file maskrcnn_resnet50_fpn_v2_coco-73cbd019.pth or xsection train-detector's output; "
                   "default: that COCO file in torch's hub cache, <torch hub dir>/checkpoints/)")
    p.add_argument("--score-threshold", type=float, default=0.5, help="with --masks maskrcnn: keep detections "
                   "scoring above this, any class (default 0.5)")
    p.add_argument("--poses", choices=POSE_MODES, default="auto", help="camera poses: 'recording' (its own), "
                   "'estimate' (RGB-D odometry, Open3D), 'auto' (default: estimate when the recording has none)")
    p.add_argument("--device", default="cpu", help="with --checkpoint or --masks maskrcnn: auto, cpu, cuda "
                   "(default cpu)")
    p.add_argument("--strict", action="store_true", help="a frame without a mask or prediction file is an error")
    p.add_argument("--frames", type=int, help="at most N frames (after --stride)")
    p.add_argument("--stride", type=int, default=1, help="every K-th frame (default 1)")
    p.add_argument("--voxel-size", type=float, default=0.004, help="metres (default 0.004)")
    p.add_argument("--truncation-voxels", type=float, default=2.0, help="tau in voxels (default 2)")
    p.add_argument("--bounds", type=float, nargs=6, metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
                   help="world-frame box in metres (default: fitted to the masked depth, robust percentiles)")
    p.add_argument("--rule", choices=["paper", "inside"], default="paper",
                   help="occupancy: 'paper' = observed and tsdf < tau, 'inside' = tsdf < 0")
    p.add_argument("--tolerance", type=float, default=recordings.DEFAULT_TOLERANCE_S,
                   help="TUM: largest rgb-depth time difference in seconds (default 0.02)")
    p.add_argument("--max-pose-gap", type=float, default=recordings.DEFAULT_MAX_POSE_GAP_S,
                   help="TUM: longest groundtruth.txt gap to interpolate across, seconds (default 0.1)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out folder")
    p.add_argument("--quiet", action="store_true")


def reconstruct_run(args) -> int:
    """Run ``xsection reconstruct`` with parsed ``args`` and print a summary; returns the exit status."""
    report = reconstruct(Path(args.recording), Path(args.out), args.format, args.intrinsics, args.masks,
                         Path(args.predictions) if args.predictions else None, args.no_thickness,
                         Path(args.checkpoint) if args.checkpoint else None, args.device, args.frames, args.stride,
                         args.voxel_size, args.truncation_voxels, args.bounds, args.rule, args.strict, args.tolerance,
                         args.max_pose_gap, args.overwrite, progress=not args.quiet, poses=args.poses,
                         detector_weights=Path(args.detector_weights) if args.detector_weights else None,
                         score_threshold=args.score_threshold)
    f = report["frames"]
    print(f"fused {f['used']} of {f['in_recording']} frames into {args.out} (skipped: "
          f"{f['skipped_by_reason'] or 'none'}); thickness: {report['thickness']}")
    if report["metrics"]:
        m = report["metrics"]
        print(f"IoU {m['iou']:.3f}, precision {m['precision']:.3f}, recall {m['recall']:.3f} (rule "
              f"{report['settings']['rule']})")
        if m.get("df"):
            d = m["df"]
            print(f"DF on the same frames: IoU {d['iou']:.3f}, precision {d['precision']:.3f}, recall "
                  f"{d['recall']:.3f}")
    return 0
