"""Fuse a rendered tabletop sequence (``xsection_toolkit.pipelines.tabletop``) with three thickness sources and compare them.

- **DF**: depth only (the baseline);
- **Ours (GT thickness)**: the rendered ground-truth thickness, the upper bound of the method;
- **Ours (predicted)**: thickness maps predicted by the trainer (``xsection predict``), if given;
- **Ours (predicted, uncertainty)**: the same maps with their ``thickness_sigma`` (a model trained with
  ``--uncertainty``), where the prediction files hold one: pixels whose thickness is too uncertain get the DF
  update (``TSDFVolume.integrate(thickness_sigma_m=...)``, rule in ``fusion/volume.py``);
- **L-layer GT thickness (L=k)**: where the sequence stores ``layers`` (rendered with ``layers: L > 1``), the
  first k rendered solid intervals of each object pixel's ray (``TSDFVolume.integrate(intervals_m=...)``): free
  space between a wall's exit and the next entry, so a mug or bowl seen from the side keeps its far wall and its
  empty inside. Intervals on or behind the table's top plane are dropped (the table is not evaluated), and each
  ray's intervals are moved along it so that the first entry is the frame's (possibly noisy) depth, so all
  methods fuse the same depth frames.

As in the paper's evaluation only the objects are fused (depth masked by their instance ids, the table left
out), and the ground truth is the solid voxelisation of the object meshes at their poses on the TSDF grid.
Outputs: ``report.md`` (the paper's Table 3 layout, one column per method; with layers also per object),
``metrics.csv``/``.json`` per frame, ``curves.png`` (the paper's Figure 8: metric against frames fused) and the
final meshes as PLY.

Per-object figures: every voxel within ``object_margin_m`` of an object's ground-truth voxels belongs to its
nearest object; an object's IoU / precision / recall count only its own voxels (its ground truth against the
prediction there), so a neighbour's false positives are charged to the neighbour they are nearest to.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from xsection_toolkit.dataset_spec.camera import transform_points
from xsection_toolkit.dataset_spec.npz import read_npz
from xsection_toolkit.fusion import TSDFVolume, VoxelGrid
from xsection_toolkit.fusion.groundtruth import voxelize_meshes
from xsection_toolkit.fusion.metrics import FusionEvaluator, occupancy_metrics, plot_curves


def metrics_table(values: dict) -> list[str]:
    """Markdown rows in the paper's Table 3 layout: one column per method, rows IoU / Precision / Recall."""
    methods = list(values)
    rows = ["| " + " | ".join(["metric", *methods]) + " |", "|" + "---|" * (len(methods) + 1)]
    for metric, label in (("iou", "IoU"), ("precision", "Precision"), ("recall", "Recall")):
        rows.append("| " + " | ".join([label, *(f"{values[m][metric]:.3f}" for m in methods)]) + " |")
    return rows


def sequence_grid(description: dict, voxel_size: float, margin_m: float = 0.03) -> tuple[VoxelGrid, list, list]:
    """A grid around the union of the objects' bounding boxes; returns (grid, meshes, poses)."""
    import trimesh

    meshes, poses, corners = [], [], []
    for o in description["objects"]:
        m = trimesh.load(o["mesh"], force="mesh")
        m.merge_vertices(merge_tex=True, merge_norm=True)  # OBJ UV seams split vertices; solidity is geometric
        T = np.array(o["world_from_object"])
        meshes.append(m)
        poses.append(T)
        c = trimesh.bounds.corners(m.bounds)
        corners.append(transform_points(T, c))
    pts = np.concatenate(corners)
    return VoxelGrid.from_bounds(pts.min(0) - margin_m, pts.max(0) + margin_m, voxel_size), meshes, poses


def table_top_depth(description: dict, K: np.ndarray, world_from_camera: np.ndarray, shape: tuple) -> np.ndarray:
    """(H, W) float64 planar z at which each pixel ray meets the plane of the table's top face (``inf`` where it
    does not in front of the camera); the table is described in ``sequence.json`` (mesh and pose)."""
    import trimesh

    from xsection_toolkit.dataset_spec.camera import pixel_rays

    table = description["table"]
    T = np.array(table["world_from_object"], dtype=np.float64)
    top = trimesh.load(table["mesh"], force="mesh").bounds[1, 2]
    normal, point = T[:3, 2], T[:3, :3] @ np.array([0.0, 0.0, top]) + T[:3, 3]
    rays = pixel_rays(K, shape[1], shape[0]) @ world_from_camera[:3, :3].T  # world directions, camera z = 1
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (point - world_from_camera[:3, 3]) @ normal / (rays @ normal)
    return np.where(np.isfinite(s) & (s > 0), s, np.inf)


def object_intervals(layers: np.ndarray, depth: np.ndarray, mask: np.ndarray, cut_z: np.ndarray,
                     tolerance_m: float = 2e-5) -> tuple[np.ndarray, int]:
    """The rendered intervals of the objects only, as ``TSDFVolume.integrate(intervals_m=...)`` takes them.

    ``layers``: (H, W, L, 2) float32 metres, the render's solid intervals across all objects (the table too);
    ``depth``: (H, W) float32 metres, the frame's depth (0 = hole); ``mask``: (H, W) bool object pixels;
    ``cut_z``: (H, W) planar z of the table top (:func:`table_top_depth`). Drops intervals that start on or behind
    the table top (within ``tolerance_m``) and ends the others there; moves each ray's intervals by
    ``depth - first entry`` (so the first entry is the measured depth); removes empty intervals; where two
    consecutive intervals overlap by rounding, ends the first at the second's entry. Pixels without depth or
    outside ``mask`` get no interval; one whose intervals all vanish keeps its depth as a zero-length interval (the
    DF update). Returns (intervals (H, W, L, 2) float32, number of rounding overlaps ended).
    """
    iv = np.asarray(layers, dtype=np.float64).copy()
    e, x = iv[..., 0], iv[..., 1]
    cut = cut_z[..., None]
    keep = (e > 0) & (e < cut - tolerance_m)
    x = np.minimum(x, cut)
    present = (depth > 0) & mask & (e[..., 0] > 0)
    shift = np.where(present, depth - e[..., 0], 0.0)[..., None]
    e, x = e + shift, x + shift
    keep &= (x > e) & present[..., None]
    order = np.argsort(~keep, axis=-1, kind="stable")  # kept intervals first, in their order
    e, x, keep = (np.take_along_axis(a, order, -1) for a in (e, x, keep))
    e, x = np.where(keep, e, 0.0), np.where(keep, x, 0.0)
    nxt = np.concatenate([e[..., 1:], np.zeros_like(e[..., :1])], axis=-1)
    overlap = keep & (nxt > 0) & (nxt < x)
    x = np.where(overlap, nxt, x)
    dead = present & ~keep[..., 0]
    e[..., 0] = np.where(dead, depth, e[..., 0])
    x[..., 0] = np.where(dead, depth, x[..., 0])
    return np.stack([e, x], axis=-1).astype(np.float32), int(np.count_nonzero(overlap))


def object_regions(grid: VoxelGrid, meshes, poses, margin_m: float) -> np.ndarray:
    """(nx, ny, nz) int16: for each voxel within ``margin_m`` of some object's solid voxelisation, the index of the
    nearest object (ties: the lower index), -1 elsewhere."""
    from scipy import ndimage

    from xsection_toolkit.fusion.groundtruth import voxelize_mesh

    labels = np.full(grid.shape, -1, np.int16)
    for i, (m, T) in enumerate(zip(meshes, poses)):
        occ = voxelize_mesh(m, grid, T)
        labels[occ & (labels < 0)] = i
    dist, idx = ndimage.distance_transform_edt(labels < 0, return_indices=True)
    near = labels[tuple(idx)]
    return np.where(dist * grid.voxel_size <= margin_m, near, -1).astype(np.int16)


def sequence_frame_paths(sequence_dir: Path) -> list[Path]:
    """The frame files of a rendered sequence in order, as :func:`~xsection_toolkit.dataset_spec.sequence.load_frames`
    reads them; a frame's name (its stem) is what its prediction is named by."""
    from xsection_toolkit.dataset_spec.sequence import FRAMES_DIR

    return sorted((Path(sequence_dir) / FRAMES_DIR).glob("[0-9]*.npz"))


def pair_predictions(frame_paths: list[Path], all_frames: list[Path], predictions_dir: Path,
                     strict: bool = False) -> tuple[dict[str, Path], dict]:
    """Pair each frame with the prediction of the same stem (``xsection predict`` writes ``OUT/<frame stem>.npz``).

    ``frame_paths`` are the frames fused, ``all_frames`` every frame of the sequence (a prediction of a frame
    beyond ``--frames`` is not a stray). Returns ``{stem: prediction path}`` and the counts for the report.
    A frame without a prediction, or a prediction without a frame, is a skip with a warning on stderr, or with
    ``strict`` a ``FileNotFoundError`` naming it; never a shift of the later pairs.
    """
    import sys

    predictions_dir = Path(predictions_dir)
    if not predictions_dir.is_dir():
        raise FileNotFoundError(f"{predictions_dir}: no such folder of predictions (run xsection predict on the "
                                f"sequence)")
    predicted = {p.stem: p for p in sorted(predictions_dir.glob("*.npz"))}
    known = {p.stem for p in all_frames}
    missing = [p for p in frame_paths if p.stem not in predicted]
    strays = [stem for stem in predicted if stem not in known]
    if strict and (missing or strays):
        first = (f"{missing[0]}: no prediction {predictions_dir / (missing[0].stem + '.npz')}" if missing else
                 f"{predicted[strays[0]]}: no frame {strays[0]} in {frame_paths[0].parent if frame_paths else ''}")
        raise FileNotFoundError(f"{first} ({len(missing)} frames without a prediction, {len(strays)} predictions "
                                f"without a frame; --strict)")
    for p in missing:
        print(f"warning: {p}: no prediction {predictions_dir / (p.stem + '.npz')}: frame skipped for the predicted "
              f"methods", file=sys.stderr)
    folder = all_frames[0].parent if all_frames else Path("frames")
    for stem in strays:
        print(f"warning: {predicted[stem]}: no frame {stem} in {folder}: prediction skipped", file=sys.stderr)
    pairs = {p.stem: predicted[p.stem] for p in frame_paths if p.stem in predicted}
    return pairs, {"paired": len(pairs), "frames_without_prediction": [p.stem for p in missing],
                   "predictions_without_frame": strays}


def evaluate_sequence(sequence_dir: Path, out_dir: Path, predictions_dir: Path | None = None, frames: int = 50,
                      voxel_size: float = 0.004, truncation_voxels: float = 2.0, rule: str = "paper",
                      progress: bool = True, max_sigma_ratio: float | None = None, layers=None,
                      object_margin_m: float = 0.02, strict: bool = False) -> dict:
    """Run the comparison and write the report; returns ``{"table": {method: {iou, precision, recall}}, "final":
    ..., "per_object": {method: {object: {...}}}, ...}`` (with ``predictions_dir`` also ``"predictions"``: the
    pairing counts of :func:`pair_predictions`).

    ``layers``: layer counts k of the "L-layer GT thickness (L=k)" methods (each <= the sequence's stored L);
    None: one method with every stored layer, where the sequence stores layers with L > 1. Predictions are
    paired with frames by name; ``strict`` makes a frame or prediction without its partner an error.
    """
    import sys

    from tqdm import tqdm

    from xsection_toolkit.dataset_spec.sequence import load_description

    sequence_dir, out_dir = Path(sequence_dir), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    description = load_description(sequence_dir)
    grid, meshes, poses = sequence_grid(description, voxel_size)
    gt = voxelize_meshes(meshes, grid, poses, names=[o["name"] for o in description["objects"]])
    tau = truncation_voxels * voxel_size
    object_ids = [o["instance"] for o in description["objects"]]
    with_gt = FusionEvaluator(grid, tau, gt, rule=rule, warn_outside=1.01)
    with_pred = FusionEvaluator(grid, tau, gt, rule=rule, warn_outside=1.01) if predictions_dir else None
    with_unc = None  # made on the first prediction file that holds a thickness_sigma
    unc_kwargs = {} if max_sigma_ratio is None else {"max_sigma_ratio": max_sigma_ratio}
    all_paths = sequence_frame_paths(sequence_dir)
    paths = all_paths[:frames]
    if not paths:
        raise FileNotFoundError(f"{sequence_dir}/frames: no frames (render the sequence first)")
    frame_list = []
    for p in paths:
        frame_list.append(read_npz(p, ("depth", "K", "world_from_camera", "instance", "thickness"), what="frame"))
    pairs, pairing = pair_predictions(paths, all_paths, predictions_dir, strict) if predictions_dir else ({}, None)
    fused_pred = 0
    stored = frame_list[0]["layers"].shape[2] if frame_list and "layers" in frame_list[0] else 0
    if layers is None:
        layers = (stored,) if stored > 1 else ()
    layers = tuple(int(k) for k in layers)
    if any(k < 1 or k > stored for k in layers):
        raise ValueError(f"layers: {layers} asks for more layers than {sequence_dir} stores ({stored}; render the "
                         "sequence with --layers L)")
    multi = {k: TSDFVolume.from_grid(grid, tau, warn_outside=1.01) for k in layers}
    multi_rows = {k: [] for k in layers}
    overlaps = 0
    for i, (path, f) in enumerate(tqdm(list(zip(paths, frame_list)), unit="frame", desc="fusing",
                                       disable=not progress, file=sys.stderr)):
        mask = np.isin(f["instance"], object_ids)
        thickness = np.where(mask, f["thickness"], 0.0).astype(np.float32)
        with_gt.add_frame(f["depth"], f["K"], f["world_from_camera"], thickness, mask=mask, frame_id=i)
        if multi:
            if "layers" not in f:
                raise ValueError(f"{sequence_dir} frame {i}: no 'layers' (every frame must store them)")
            cut = table_top_depth(description, f["K"], f["world_from_camera"], f["depth"].shape)
            for k, vol in multi.items():
                iv, n = object_intervals(f["layers"][:, :, :k], f["depth"], mask, cut)
                overlaps += n
                vol.integrate(None, f["K"], f["world_from_camera"], intervals_m=iv)
                multi_rows[k].append(occupancy_metrics(vol.occupancy(rule), gt).__dict__)
        if with_pred is not None and path.stem in pairs:
            pred_path = pairs[path.stem]
            z = read_npz(pred_path, ("thickness",), what="prediction")
            if z["thickness"].shape != mask.shape:
                raise ValueError(f"{pred_path}: field 'thickness' has shape {z['thickness'].shape}, the frame's "
                                 f"{mask.shape}")
            pred = np.where(mask, z["thickness"], 0.0).astype(np.float32)
            sigma = z["thickness_sigma"].astype(np.float32) if "thickness_sigma" in z else None
            with_pred.add_frame(f["depth"], f["K"], f["world_from_camera"], pred, mask=mask, frame_id=i)
            if sigma is not None:
                if with_unc is None:
                    if fused_pred:
                        raise ValueError(f"{pred_path}: thickness_sigma appears only from frame {path.stem} on")
                    with_unc = FusionEvaluator(grid, tau, gt, rule=rule, warn_outside=1.01)
                with_unc.add_frame(f["depth"], f["K"], f["world_from_camera"], pred, mask=mask, frame_id=i,
                                   thickness_sigma_m=sigma, **unc_kwargs)
            fused_pred += 1

    methods = {"DF": (with_gt, "df"), "Ours (GT thickness)": (with_gt, "ours")}
    if with_pred is not None:
        methods["Ours (predicted)"] = (with_pred, "ours")
    if with_unc is not None:
        methods["Ours (predicted, uncertainty)"] = (with_unc, "ours")
    table = {name: ev.summary("mean")[key] for name, (ev, key) in methods.items()}
    final = {name: occupancy_metrics(getattr(ev, key).occupancy(rule), gt).__dict__ for name, (ev, key) in methods.items()}
    volumes = {name: getattr(ev, key) for name, (ev, key) in methods.items()}
    for k, rows in multi_rows.items():
        name = f"L-layer GT thickness (L={k})"
        table[name] = {m: float(np.nanmean([r[m] for r in rows])) for m in ("iou", "precision", "recall")}
        final[name] = rows[-1]
        volumes[name] = multi[k]
    names = [o["name"] for o in description["objects"]]
    per_object = {}
    if multi:
        regions = object_regions(grid, meshes, poses, object_margin_m)
        for name, vol in volumes.items():
            occ = vol.occupancy(rule)
            per_object[name] = {n: occupancy_metrics(occ, gt, regions == j).__dict__ for j, n in enumerate(names)}
    settings = with_gt.settings
    report = [f"# Fusion of {sequence_dir.name}: {len(frame_list)} frames", "",
              "Mean over the frames fused so far, after each frame (the paper's Table 3 averages the first 50 frames).", "",
              *metrics_table(table), "", "After the last frame:", "", *metrics_table(final), ""]
    if per_object:
        report += [f"Per object after the last frame (voxels within {object_margin_m * 1000:.0f} mm of an object, "
                   "each given to its nearest object):", ""]
        for n in names:
            report += [f"**{n}**", "", *metrics_table({m: per_object[m][n] for m in per_object}), ""]
    report += [f"- occupancy: {settings['occupancy_rule_text']}", f"- voxels: {settings['voxels']}",
               f"- grid {settings['grid_shape']} at {voxel_size * 1000:.1f} mm, truncation {tau * 1000:.1f} mm; "
               f"objects only (depth masked by instance), ground truth: solid voxelisation of the object meshes",
               "- all methods fuse the same depth frames; only the thickness (or the intervals) differs", ""]
    if pairing is not None:
        report += [f"- predictions paired with frames by name: {pairing['paired']} paired, "
                   f"{len(pairing['frames_without_prediction'])} frames without a prediction (not fused by the "
                   f"predicted methods), {len(pairing['predictions_without_frame'])} predictions without a frame", ""]
    (out_dir / "report.md").write_text("\n".join(report))
    with_gt.to_csv(out_dir / "metrics_gt_thickness.csv")
    with_gt.to_json(out_dir / "metrics_gt_thickness.json")
    with_gt.plot(out_dir / "curves_gt_thickness.png", title="DF vs Ours (GT thickness)")
    if multi:
        series = {m: {k: [r[f"{m}_{k}"] for r in with_gt.rows] for k in ("iou", "precision", "recall")}
                  for m in ("df", "ours")}
        labels = {"df": "DF", "ours": "first layer"}
        for k, rows in multi_rows.items():
            series[f"L{k}"] = {m: [r[m] for r in rows] for m in ("iou", "precision", "recall")}
            labels[f"L{k}"] = f"{k} layers"
        plot_curves(out_dir / "curves_layers.png", series, f"{sequence_dir.name}: DF, first-layer and L-layer GT "
                    "thickness (all objects)", labels)
    if with_pred is not None:
        with_pred.to_csv(out_dir / "metrics_predicted.csv")
        with_pred.plot(out_dir / "curves_predicted.png", title="DF vs Ours (predicted thickness)")
    for name, (ev, key) in methods.items():
        vol = getattr(ev, key)
        try:
            suffix = ("_pred_unc" if "uncertainty" in name else "_pred") if "predicted" in name else ""
            vol.extract_mesh().export(out_dir / f"mesh_{name.split(' ')[0].lower()}_{key}{suffix}.ply")
        except ValueError:
            pass  # nothing observed: no surface to extract
    for k, vol in multi.items():
        try:
            vol.extract_mesh().export(out_dir / f"mesh_layers{k}.ply")
        except ValueError:
            pass
    result = {"table": table, "final": final, "settings": settings, "frames": len(frame_list)}
    if pairing is not None:
        result["predictions"] = pairing
    if multi:
        result.update(per_object=per_object, layers_stored=stored, interval_rounding_overlaps=overlaps,
                      object_margin_m=object_margin_m)
    (out_dir / "summary.json").write_text(json.dumps(result, indent=2, default=float))
    return result


def evaluate_ycbv_video(root: Path, video: int, out_dir: Path, checkpoint: Path | None = None, frames: int = 50,
                        truncation_voxels: float = 2.0, rule: str = "paper", progress: bool = True,
                        renderer=None) -> dict:
    """The paper's multi-frame evaluation on one YCB-Video video: its first ``frames`` frames fused with DF, with
    thickness rendered from the ground-truth poses (upper bound) and, given a checkpoint, with predicted thickness.

    Ground truth is the authors' convention: the objects at ``inverse(rotation_translation_matrix) @ pose`` of the
    first frame, voxelised solid on the 256^3 grid over x, y in [-0.75, 0.75] m, z in [-0.3, 1.2] m. Depth is
    masked by the label image (objects only), as in the paper's supplementary material.
    """
    import sys

    from tqdm import tqdm

    from xsection_toolkit.blender_addon.renderer import session
    from xsection_toolkit.dataset_spec.camera import PinholeCamera
    from xsection_toolkit.dataset_spec.scene import ObjectSpec, RenderSettings, Scene
    from xsection_toolkit.fusion.groundtruth import ycbv_grid
    from xsection_toolkit.pipelines.ycbv import YCBVideo

    data = YCBVideo(root)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    frame_ids = data.frames(video)[:frames]
    if not frame_ids:
        raise FileNotFoundError(f"{root}/data/{video:04d}: no frames")
    grid = ycbv_grid()
    first = data.read_frame(video, frame_ids[0])
    meshes = []
    for o in first.objects:
        m = data.load_model(o.class_name)
        m.merge_vertices(merge_tex=True, merge_norm=True)  # OBJ UV seams split vertices; solidity is geometric
        meshes.append(m)
    # The authors' convention: world_from_object = inverse(rotation_translation_matrix) @ pose.
    gt = voxelize_meshes(meshes, grid, [first.world_from_object(i) for i in range(len(meshes))],
                         names=[o.class_name for o in first.objects])
    tau = truncation_voxels * grid.voxel_size
    with_gt = FusionEvaluator(grid, tau, gt, rule=rule, warn_outside=1.01)
    with_pred = FusionEvaluator(grid, tau, gt, rule=rule, warn_outside=1.01) if checkpoint else None
    model = None
    if checkpoint:
        from xsection_toolkit.trainer.checkpoint import load_model
        from xsection_toolkit.trainer.predict import masks_from_instance, predict_frame

        model, _ = load_model(checkpoint, "cpu")
    with session(renderer) as renderer:
        for fid in tqdm(frame_ids, unit="frame", desc=f"fusing {video:04d}", disable=not progress, file=sys.stderr):
            f = data.read_frame(video, fid)
            h, w = f.label.shape
            objects = [ObjectSpec(data.model_path(o.class_name), o.camera_from_object, o.class_name) for o in f.objects]
            r = renderer.render(Scene(PinholeCamera(f.K, w, h), np.eye(4), objects, [],
                                      RenderSettings(samples=1, denoise=False, passes=("instance", "thickness")),
                                      source=str(data.frame_path(video, fid, "meta.mat"))))
            mask = f.label > 0
            thickness = np.where(mask, r.thickness, 0.0).astype(np.float32)
            with_gt.add_frame(f.depth_m, f.K, f.world_from_camera, thickness, mask=mask, frame_id=fid)
            if with_pred is not None:
                pred = predict_frame(model, f.rgb, f.depth_m, masks_from_instance(f.label), K=f.K).thickness
                with_pred.add_frame(f.depth_m, f.K, f.world_from_camera, np.where(mask, pred, 0.0).astype(np.float32),
                                    mask=mask, frame_id=fid)
    methods = {"DF": (with_gt, "df"), "Ours (GT thickness)": (with_gt, "ours")}
    if with_pred is not None:
        methods["Ours (predicted)"] = (with_pred, "ours")
    table = {name: ev.summary("mean")[key] for name, (ev, key) in methods.items()}
    lines = [f"# YCB-Video {video:04d}: first {len(frame_ids)} frames", "", *metrics_table(table)]
    st = with_gt.settings
    lines += ["", f"- mean over frames; occupancy: {st['occupancy_rule_text']}; voxels: {st['voxels']}",
              f"- grid {st['grid_shape']} ({grid.voxel_size * 1000:.2f} mm) in the world frame inverse(rotation_translation_matrix); "
              f"truncation {tau * 1000:.1f} mm; depth masked by the label image", ""]
    (out_dir / "report.md").write_text("\n".join(lines))
    with_gt.to_csv(out_dir / "metrics_gt_thickness.csv")
    with_gt.plot(out_dir / "curves_gt_thickness.png", title=f"YCB-Video {video:04d}: DF vs Ours (GT thickness)")
    if with_pred is not None:
        with_pred.to_csv(out_dir / "metrics_predicted.csv")
        with_pred.plot(out_dir / "curves_predicted.png", title=f"YCB-Video {video:04d}: DF vs Ours (predicted)")
    result = {"table": table, "settings": st, "frames": len(frame_ids)}
    (out_dir / "summary.json").write_text(json.dumps(result, indent=2, default=float))
    return result


def fuse_add_arguments(p) -> None:
    """Add the ``xsection fuse`` options to the argparse parser ``p``."""
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--sequence", help="a rendered tabletop sequence (xsection tabletop)")
    src.add_argument("--ycbv", metavar="ROOT", help="a YCB-Video root; fuse --video's first --frames frames")
    p.add_argument("--video", type=int, nargs="+", help="YCB-Video videos (default: the validation videos 48-59 found)")
    p.add_argument("--checkpoint", help="with --ycbv: a trainer checkpoint for predicted thickness")
    p.add_argument("--predictions", help="with --sequence: predicted thickness maps <frame>.npz (xsection predict), "
                   "paired with the frames by name; a frame or prediction without its partner is skipped with a "
                   "warning")
    p.add_argument("--strict", action="store_true",
                   help="with --predictions: a frame without a prediction or a prediction without a frame is an error")
    p.add_argument("--out", required=True, help="report folder")
    p.add_argument("--frames", type=int, default=50, help="first N frames (default 50, as the paper)")
    p.add_argument("--voxel-size", type=float, default=0.004, help="metres (default 0.004)")
    p.add_argument("--truncation-voxels", type=float, default=2.0, help="tau in voxels (default 2)")
    p.add_argument("--layers", type=int, nargs="+",
                   help="with --sequence: fuse the first k rendered layers for each k given (default: all stored "
                   "layers, if the sequence stores more than one)")
    p.add_argument("--rule", choices=["paper", "inside"], default="paper",
                   help="occupancy: 'paper' = observed and tsdf < tau (normalised < 1), 'inside' = tsdf < 0")
    p.add_argument("--quiet", action="store_true")


def fuse_run(args) -> int:
    """Run ``xsection fuse`` with parsed ``args`` and print the report; returns the exit status."""
    if args.ycbv:
        from xsection_toolkit.pipelines.ycbv import YCBVideo, is_validation_video

        videos = args.video or [v for v in YCBVideo(args.ycbv).sequences() if is_validation_video(v)]
        if not videos:
            raise ValueError(f"{args.ycbv}: no validation videos (0048-0059) found; pass --video")
        for v in videos:
            evaluate_ycbv_video(Path(args.ycbv), v, Path(args.out) / f"{v:04d}",
                                Path(args.checkpoint) if args.checkpoint else None, args.frames,
                                args.truncation_voxels, args.rule, progress=not args.quiet)
            print((Path(args.out) / f"{v:04d}" / "report.md").read_text())
        return 0
    result = evaluate_sequence(Path(args.sequence), Path(args.out), Path(args.predictions) if args.predictions else None,
                               args.frames, args.voxel_size, args.truncation_voxels, args.rule, progress=not args.quiet,
                               layers=args.layers, strict=args.strict)
    print((Path(args.out) / "report.md").read_text())
    return 0 if result["frames"] else 1
