"""Write a tiny YCB-Video dataset in exactly the released layout (see :mod:`xsection_toolkit.pipelines.ycbv`).

The real dataset cannot be downloaded here, so tests and demos use this: a few short videos of procedural
YCB-sized objects standing on a table, seen by a camera that circles the table. Every file has the real name,
format, shape and dtype; depth and labels come from a pluggable ``depth_fn`` (default: a trimesh ray-cast,
:func:`raycast_depth`; the lead passes a Blender one).

World frame: z up, the table top is the plane z = 0 and the objects stand on it around the origin.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Callable, Mapping, Sequence

import numpy as np

from xsection_toolkit.dataset_spec.camera import (
    backproject,
    invert_rigid,
    look_at,
    project,
    projected_box,
    transform_points,
)
from xsection_toolkit.dataset_spec.files import atomic_write, write_bytes_atomic
from xsection_toolkit.dataset_spec.raycast import raycast
from xsection_toolkit.pipelines.ycbv import (
    IMAGE_HEIGHT,
    IMAGE_WIDTH,
    YCBV_CLASSES,
    default_intrinsics,
    is_validation_video,
)

if TYPE_CHECKING:
    import trimesh

FACTOR_DEPTH = 10000

#: depth_fn(meshes_in_camera_frame, class_indexes, K, width, height) -> (depth_m (H, W) float32, label (H, W) uint8)
DepthFn = Callable[[list, Sequence[int], np.ndarray, int, int], tuple[np.ndarray, np.ndarray]]

OBJECTS_PER_VIDEO = 3
# Table top extent (half sizes, metres) and the slots where objects stand, chosen so that every object stays
# inside the 640x480 view from the camera orbit below.
TABLE_HALF_EXTENT = (0.6, 0.45)
OBJECT_SLOTS = ((-0.09, -0.05), (0.09, -0.02), (0.0, 0.09))
ORBIT_RADIUS_M = 1.1
ORBIT_ELEVATION_DEG = 40.0
ORBIT_STEP_DEG = 4.0  # per frame: small, so that poses vary smoothly like a hand-held video

_CLASS_COLOURS = {  # RGB uint8 base colours for the synthetic shading
    "002_master_chef_can": (40, 70, 160),
    "003_cracker_box": (200, 40, 30),
    "006_mustard_bottle": (230, 200, 30),
    "061_foam_brick": (190, 60, 60),
}


# ----------------------------------------------------------------------------------------------- models


def default_models() -> dict[str, "trimesh.Trimesh"]:
    """Watertight procedural stand-ins at YCB-like sizes, metres, origin at the centre, z up.

    A cylinder (the chef can), a box (the cracker box), an ellipsoid (the mustard bottle) and a small box
    (the foam brick). Low poly on purpose: the default ray-cast is pure Python/NumPy.
    """
    import trimesh

    ellipsoid = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    ellipsoid.apply_scale((0.048, 0.030, 0.095))
    return {
        "002_master_chef_can": trimesh.creation.cylinder(radius=0.051, height=0.140, sections=32),
        "003_cracker_box": trimesh.creation.box(extents=(0.060, 0.158, 0.210)),
        "006_mustard_bottle": ellipsoid,
        "061_foam_brick": trimesh.creation.box(extents=(0.050, 0.075, 0.050)),
    }


def write_models(root: Path, models: Mapping[str, "trimesh.Trimesh"], seed: int = 0) -> dict[str, Path]:
    """Write ``models/<class>/textured.obj`` (+ ``textured_simple.obj``, ``points.xyz``) for every model."""
    import trimesh

    out = {}
    for name, mesh in models.items():
        folder = root / "models" / name
        folder.mkdir(parents=True, exist_ok=True)
        obj = mesh.export(file_type="obj", include_normals=False, include_texture=False)
        for fname in ("textured.obj", "textured_simple.obj"):
            _write_bytes(folder / fname, obj.encode())
        pts, _ = trimesh.sample.sample_surface(mesh, 2000, seed=seed)
        _write_bytes(folder / "points.xyz", "".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in pts).encode())
        out[name] = folder / "textured.obj"
    return out


# ----------------------------------------------------------------------------------------------- depth


def raycast_depth(
    meshes_in_camera_frame: Sequence, class_indexes: Sequence[int], K: np.ndarray, width: int, height: int
) -> tuple[np.ndarray, np.ndarray]:
    """Default ``depth_fn``: first-hit ray-cast (:func:`xsection_toolkit.dataset_spec.raycast.raycast`).

    ``meshes_in_camera_frame``: trimesh meshes already in the OpenCV camera frame (metres);
    ``class_indexes``: one class index (1..255) per mesh; ``K``: (3, 3) intrinsics.
    Returns ``depth_m`` (H, W) float32 planar z in metres (0 = no hit) and ``label`` (H, W) uint8 (class index
    of the first hit, 0 = none). Only pixels inside each mesh's projected box are cast, to stay fast.
    """
    K = np.asarray(K, dtype=np.float64)
    depth = np.zeros((height, width), dtype=np.float32)
    label = np.zeros((height, width), dtype=np.uint8)
    for mesh, cls in zip(meshes_in_camera_frame, class_indexes):
        box = projected_box(K, mesh.vertices, width, height)
        if box is None:
            continue
        x0, y0, x1, y1 = box
        hit = raycast([mesh], K, width, height, np.eye(4), crop=box, thickness=False)
        patch_d = depth[y0:y1, x0:x1]
        patch_l = label[y0:y1, x0:x1]
        # Along one ray the nearest hit has the smallest z, so a z-buffer composites the meshes correctly.
        nearer = (hit.depth > 0) & ((patch_d == 0) | (hit.depth < patch_d))
        patch_d[nearer] = hit.depth[nearer]
        patch_l[nearer] = cls
    return depth, label


def table_depth(K: np.ndarray, world_from_camera: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W) float64 planar depth of the table top (world z = 0 within ``TABLE_HALF_EXTENT``), 0 elsewhere."""
    rays_cam = backproject(np.ones((height, width)), K)  # z = 1 directions
    R, eye = world_from_camera[:3, :3], world_from_camera[:3, 3]
    rays_w = rays_cam @ R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        s = -eye[2] / rays_w[..., 2]  # ray parameter at z = 0; with z-normalised rays it is the planar depth
    hit = eye + rays_w * s[..., None]
    on_table = (s > 0) & (np.abs(hit[..., 0]) <= TABLE_HALF_EXTENT[0]) & (np.abs(hit[..., 1]) <= TABLE_HALF_EXTENT[1])
    return np.where(on_table, s, 0.0)


def _check_depth_fn_output(out, class_indexes, where: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        depth, label = out
    except (TypeError, ValueError):
        raise ValueError(f"{where}: depth_fn must return (depth_m, label)") from None
    depth, label = np.asarray(depth), np.asarray(label)
    if depth.shape != (IMAGE_HEIGHT, IMAGE_WIDTH) or label.shape != (IMAGE_HEIGHT, IMAGE_WIDTH):
        raise ValueError(
            f"{where}: depth_fn must return ({IMAGE_HEIGHT}, {IMAGE_WIDTH}) arrays, got {depth.shape} and {label.shape}"
        )
    if not np.all(np.isfinite(depth)) or np.any(depth < 0):
        raise ValueError(f"{where}: depth_fn returned negative or non-finite depth")
    stray = set(np.unique(label).tolist()) - {0, *map(int, class_indexes)}
    if stray:
        raise ValueError(f"{where}: depth_fn returned label values {sorted(stray)} not among {list(class_indexes)}")
    return depth.astype(np.float32), label.astype(np.uint8)


# ----------------------------------------------------------------------------------------------- scene


def _yaw(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def _axis_angle(axis: Sequence[float], angle_deg: float) -> np.ndarray:
    """(4, 4) rotation about ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    th = np.deg2rad(angle_deg)
    A = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(th) * A + (1 - np.cos(th)) * A @ A
    return T


def place_objects(models: Mapping, names: Sequence[str], rng: np.random.Generator) -> list[np.ndarray]:
    """(4, 4) ``world_from_object`` per name: standing on the table top in :data:`OBJECT_SLOTS`, random yaw."""
    poses = []
    for name, (x, y) in zip(names, OBJECT_SLOTS):
        T = _yaw(rng.uniform(0, 2 * np.pi))
        bottom = float(models[name].bounds[0, 2])  # yaw about z keeps the lowest z, so the object rests at z = 0
        T[:3, 3] = (x + rng.uniform(-0.01, 0.01), y + rng.uniform(-0.01, 0.01), -bottom)
        poses.append(T)
    return poses


def camera_orbit(n_frames: int, rng: np.random.Generator) -> list[np.ndarray]:
    """(4, 4) ``world_from_camera`` per frame: a camera circling the table, looking at its centre."""
    az0 = rng.uniform(0, 2 * np.pi)
    out = []
    for i in range(n_frames):
        az = az0 + np.deg2rad(ORBIT_STEP_DEG) * i
        el = np.deg2rad(ORBIT_ELEVATION_DEG + 3.0 * np.sin(0.3 * i))
        r = ORBIT_RADIUS_M + 0.02 * np.sin(0.2 * i)
        eye = r * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
        out.append(_upright(look_at(eye, np.array([0.0, 0.0, 0.06]))))
    return out


def _upright(world_from_camera: np.ndarray) -> np.ndarray:
    """Roll a (4, 4) ``world_from_camera`` 180 degrees about its optical axis if its image-down axis points up.

    ``xsection_toolkit.dataset_spec.camera.look_at`` currently yields cameras whose OpenCV y axis points up the world (images
    upside down); YCB-Video was filmed upright, and this guard stays correct once ``look_at`` is fixed.
    """
    if world_from_camera[2, 1] > 0:  # world z component of the camera's y (image-down) axis
        return world_from_camera @ np.diag([-1.0, -1.0, 1.0, 1.0])
    return world_from_camera


def perturbation_matrix(spec) -> tuple[int, np.ndarray, np.ndarray]:
    """Parse a wrong-pose spec into ``(object index, camera-frame delta (4, 4), object-frame delta (4, 4))``.

    ``spec`` is either a (4, 4) array (an object-frame delta: written = true @ delta, for object 0), or a dict
    with optional ``object`` (index, default 0), ``translation_m`` ((3,) metres in the camera frame, or a float
    meaning along camera x), ``rotation_deg`` (about the object's own ``axis``, default its x axis, so a
    symmetric cylinder still visibly tips). The written pose is ``cam_delta @ true @ obj_delta``.
    """
    if not isinstance(spec, Mapping):
        delta = np.asarray(spec, dtype=np.float64)
        if delta.shape != (4, 4):
            raise ValueError(f"wrong_pose_frames: a matrix perturbation must be 4x4, got {delta.shape}")
        return 0, np.eye(4), delta
    unknown = set(spec) - {"object", "translation_m", "rotation_deg", "axis"}
    if unknown:
        raise ValueError(f"wrong_pose_frames: unknown perturbation keys {sorted(unknown)}")
    t = np.asarray(spec.get("translation_m", 0.0), dtype=np.float64)
    t = np.array([float(t), 0.0, 0.0]) if t.ndim == 0 else t
    cam_delta = np.eye(4)
    cam_delta[:3, 3] = t
    obj_delta = _axis_angle(spec.get("axis", (1.0, 0.0, 0.0)), float(spec.get("rotation_deg", 0.0)))
    return int(spec.get("object", 0)), cam_delta, obj_delta


# ----------------------------------------------------------------------------------------------- images


def shade_color(
    depth_m: np.ndarray, label: np.ndarray, K: np.ndarray, classes: Sequence[str], rng: np.random.Generator
) -> np.ndarray:
    """(H, W, 3) uint8 RGB: Lambertian shading from depth normals, a head light, per-class colours."""
    pts = backproject(depth_m.astype(np.float64), K)
    n = np.cross(np.gradient(pts, axis=1), np.gradient(pts, axis=0))
    n /= np.linalg.norm(n, axis=-1, keepdims=True) + 1e-12
    view = pts / (np.linalg.norm(pts, axis=-1, keepdims=True) + 1e-12)
    lambert = np.clip(np.abs(np.sum(n * view, axis=-1)), 0.0, 1.0)
    h, w = depth_m.shape
    vv, uu = np.mgrid[0:h, 0:w]
    base = np.empty((h, w, 3))
    base[:] = (70 + 40 * vv / h)[..., None]  # background wall: a vertical grey gradient
    table = (depth_m > 0) & (label == 0)
    grain = 0.9 + 0.1 * np.sin(uu * 0.15 + 3 * np.sin(vv * 0.02))
    base[table] = np.array([150.0, 110.0, 70.0]) * grain[table, None]
    for idx in np.unique(label[label > 0]):
        name = classes[int(idx) - 1]
        base[label == idx] = _CLASS_COLOURS.get(name, tuple(int(c) for c in rng.integers(60, 220, 3)))
    lit = np.where((depth_m > 0)[..., None], base * (0.35 + 0.65 * lambert[..., None]), base)
    lit += rng.normal(0.0, 2.0, lit.shape)  # sensor noise, so the image is not piecewise constant
    return np.clip(np.round(lit), 0, 255).astype(np.uint8)


def depth_to_png(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) float metres -> (H, W) uint16 at ``FACTOR_DEPTH`` units per metre (beyond range -> 0, missing)."""
    q = np.round(np.asarray(depth_m, dtype=np.float64) * FACTOR_DEPTH)
    q[(q > np.iinfo(np.uint16).max) | (q < 0)] = 0
    return q.astype(np.uint16)


def vertmap(depth_m: np.ndarray, label: np.ndarray, K: np.ndarray, cls: Sequence[int], camera_from_object) -> np.ndarray:
    """(H, W, 3) float32 object-frame coordinates (metres) of each labelled pixel's surface point, 0 elsewhere."""
    pts = backproject(depth_m.astype(np.float64), K)
    out = np.zeros(pts.shape, dtype=np.float32)
    for c, T in zip(cls, camera_from_object):
        m = label == c
        out[m] = transform_points(invert_rigid(T, "camera_from_object"), pts[m])
    return out


# ----------------------------------------------------------------------------------------------- writing


def _write_bytes(path: Path, data: bytes) -> None:
    # A crash never leaves a half-written frame behind; no fsync: a fixture is made again, not recovered.
    write_bytes_atomic(path, data, fsync=False)


def _write_png(path: Path, img: np.ndarray) -> None:
    import cv2

    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)  # OpenCV encodes BGR; the file holds RGB
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    _write_bytes(path, buf.tobytes())


def _write_mat(path: Path, fields: dict) -> None:
    import scipy.io

    with atomic_write(path, fsync=False) as tmp, open(tmp, "wb") as f:
        # MATLAB v5, compressed: the (mostly zero) vertmap would otherwise be 3.7 MB per frame.
        scipy.io.savemat(f, fields, format="5", do_compression=True, oned_as="column")


def meta_fields(
    cls: Sequence[int], K: np.ndarray, camera_from_object: np.ndarray, world_from_camera: np.ndarray, vmap: np.ndarray
) -> dict:
    """The ``-meta.mat`` dict with the real shapes and dtypes (``poses`` 2-D (3, 4) for a single object)."""
    poses = np.ascontiguousarray(np.transpose(camera_from_object[:, :3, :4], (1, 2, 0)))  # (3, 4, N)
    if poses.shape[2] == 1:
        poses = poses[:, :, 0]  # what MATLAB writes for N = 1: trailing singleton axes are dropped
    centers = project(K, camera_from_object[:, :3, 3]) if len(cls) else np.zeros((0, 2))
    return {
        "cls_indexes": np.asarray(cls, dtype=np.uint8).reshape(-1, 1),
        "factor_depth": np.array([[FACTOR_DEPTH]], dtype=np.uint16),
        "intrinsic_matrix": np.asarray(K, dtype=np.float64),
        "poses": poses.astype(np.float64),
        "center": centers.astype(np.float64),
        "rotation_translation_matrix": invert_rigid(world_from_camera, "world_from_camera")[:3, :4].astype(np.float64),
        "vertmap": vmap.astype(np.float32),
    }


def box_lines(meshes_in_camera_frame: Sequence, names: Sequence[str], K: np.ndarray) -> str:
    """``-box.txt`` text: each model's projected vertex extent, clipped to the image, as ``name x1 y1 x2 y2``."""
    lines = []
    for mesh, name in zip(meshes_in_camera_frame, names):
        uv = project(K, np.asarray(mesh.vertices))
        x1, y1 = np.clip(uv.min(axis=0), 0, (IMAGE_WIDTH - 1, IMAGE_HEIGHT - 1))
        x2, y2 = np.clip(uv.max(axis=0), 0, (IMAGE_WIDTH - 1, IMAGE_HEIGHT - 1))
        lines.append(f"{name} {x1:.2f} {y1:.2f} {x2:.2f} {y2:.2f}\n")
    return "".join(lines)


def _in_camera(models: Mapping, names: Sequence[str], camera_from_object: np.ndarray) -> list:
    return [models[n].copy().apply_transform(T) for n, T in zip(names, camera_from_object)]


def write_fixture(
    root: str | Path,
    *,
    videos: Sequence[int] = (1, 60),
    frames_per_video: int = 3,
    depth_fn: DepthFn | None = None,
    models: Mapping[str, "trimesh.Trimesh"] | None = None,
    seed: int = 0,
    wrong_pose_frames: Mapping[tuple[int, int], object] | None = None,
    single_object_frame: tuple[int, int] | None | str = "auto",
    table: bool = True,
) -> dict:
    """Write a small YCB-Video dataset under ``root`` in the real layout and return what was written.

    ``videos``: video numbers (keep one below 60 and one at/above 60 to exercise both cameras);
    ``frames_per_video``: frames 1..n of each; ``depth_fn``: see :data:`DepthFn` (default
    :func:`raycast_depth`); ``models``: ``{class_name: trimesh.Trimesh}`` in metres (default
    :func:`default_models`); each video shows up to 3 of them.
    ``wrong_pose_frames``: ``{(seq, frame): perturbation}`` (see :func:`perturbation_matrix`): that frame's meta
    gets the perturbed pose while its depth and colour are rendered with the true pose. As in the real dataset,
    where labels, vertmap, boxes and centres were rendered from the annotated poses, those follow the written
    (wrong) pose, so the depth is the only thing that disagrees.
    ``single_object_frame``: the frame whose scene holds only its video's first object (``poses`` then loads as
    2-D (3, 4)); ``"auto"`` = the last frame of the last video, None = none.
    ``table``: add the table top (world z = 0) to the depth where no object is hit (label stays 0).

    Returns a dict: ``root``, ``videos``, ``frames`` {seq: [frame]}, ``objects`` {(seq, frame): [class_index]},
    ``classes`` (the 21 names), ``K`` {seq: (3, 3)}, ``camera_from_object`` {(seq, frame): (N, 4, 4) true poses},
    ``world_from_camera`` {(seq, frame): (4, 4)}, ``depth_m`` / ``label`` {(seq, frame): depth_fn output for the
    true scene, before the table and quantisation}, ``single_object_frames``, ``wrong_pose_frames``
    {(seq, frame): {object, class_name, true, written}}, ``image_sets`` {name: [(seq, frame)]}, ``models``
    {class_name: path}, ``factor_depth``.
    """
    root = Path(root)
    depth_fn = depth_fn or raycast_depth
    models = dict(models) if models is not None else default_models()
    unknown = sorted(set(models) - set(YCBV_CLASSES))
    if unknown or not models:
        raise ValueError(f"write_fixture: models must be keyed by YCB-Video class names; unknown {unknown}")
    videos = [int(v) for v in videos]
    if len(set(videos)) != len(videos) or any(not 0 <= v <= 9999 for v in videos):
        raise ValueError(f"write_fixture: videos must be distinct numbers 0..9999, got {videos}")
    if frames_per_video < 1:
        raise ValueError(f"write_fixture: frames_per_video must be >= 1, got {frames_per_video}")
    if single_object_frame == "auto":
        single_object_frame = (videos[-1], frames_per_video)
    wrong = {(int(s), int(f)): perturbation_matrix(p) for (s, f), p in (wrong_pose_frames or {}).items()}
    valid_frames = {(s, f) for s in videos for f in range(1, frames_per_video + 1)}
    stray = sorted(set(wrong) - valid_frames)
    if stray:
        raise ValueError(f"write_fixture: wrong_pose_frames {stray} are not written frames")

    root.mkdir(parents=True, exist_ok=True)
    _write_bytes(root / "classes.txt", "".join(f"{n}\n" for n in YCBV_CLASSES).encode())
    report = {
        "root": root, "videos": videos, "frames": {}, "objects": {}, "classes": list(YCBV_CLASSES), "K": {},
        "camera_from_object": {}, "world_from_camera": {}, "depth_m": {}, "label": {},
        "single_object_frames": [], "wrong_pose_frames": {}, "models": write_models(root, models, seed),
        "factor_depth": FACTOR_DEPTH,
    }
    pool = list(models)
    for k, seq in enumerate(videos):
        rng = np.random.default_rng([seed, seq])
        names = [pool[(k + j) % len(pool)] for j in range(min(OBJECTS_PER_VIDEO, len(pool)))]
        world_from_object = place_objects(models, names, rng)
        K = default_intrinsics(seq)
        report["K"][seq] = K
        folder = root / "data" / f"{seq:04d}"
        folder.mkdir(parents=True, exist_ok=True)
        for i, world_from_camera in enumerate(camera_orbit(frames_per_video, rng)):
            frame = i + 1
            n_obj = 1 if (seq, frame) == single_object_frame else len(names)
            if n_obj == 1:
                report["single_object_frames"].append((seq, frame))
            _write_frame(
                folder, seq, frame, models, names[:n_obj], world_from_object[:n_obj], world_from_camera, K,
                depth_fn, wrong.get((seq, frame)), table, rng, report,
            )
        report["frames"][seq] = list(range(1, frames_per_video + 1))
    report["image_sets"] = write_image_sets(root, report["frames"])
    return report


def _write_frame(folder, seq, frame, models, names, world_from_object, world_from_camera, K, depth_fn, wrong, table,
                 rng, report) -> None:
    """Render and write the five files of one frame, recording what was written in ``report``."""
    cls = [YCBV_CLASSES.index(n) + 1 for n in names]
    camera_from_world = invert_rigid(world_from_camera, "world_from_camera")
    true_poses = np.stack([camera_from_world @ T for T in world_from_object])
    written = true_poses.copy()
    if wrong is not None:
        obj, cam_delta, obj_delta = wrong
        if not 0 <= obj < len(names):
            raise ValueError(f"write_fixture: wrong pose for ({seq}, {frame}) names object {obj} of {len(names)}")
        written[obj] = cam_delta @ true_poses[obj] @ obj_delta
        report["wrong_pose_frames"][(seq, frame)] = {
            "object": obj, "class_name": names[obj], "true": true_poses[obj], "written": written[obj],
        }
    where = f"write_fixture({seq:04d}/{frame:06d})"
    true_meshes = _in_camera(models, names, true_poses)
    depth, label = _check_depth_fn_output(depth_fn(true_meshes, cls, K, IMAGE_WIDTH, IMAGE_HEIGHT), cls, where)
    if wrong is None:
        ann_meshes, ann_depth, ann_label = true_meshes, depth, label
    else:
        ann_meshes = _in_camera(models, names, written)
        ann_depth, ann_label = _check_depth_fn_output(
            depth_fn(ann_meshes, cls, K, IMAGE_WIDTH, IMAGE_HEIGHT), cls, where
        )
    sensor = depth.astype(np.float64)
    if table:
        sensor = np.where(sensor > 0, sensor, table_depth(K, world_from_camera, IMAGE_WIDTH, IMAGE_HEIGHT))

    stem = f"{frame:06d}"
    _write_png(folder / f"{stem}-color.png", shade_color(sensor, label, K, YCBV_CLASSES, rng))
    _write_png(folder / f"{stem}-depth.png", depth_to_png(sensor))
    _write_png(folder / f"{stem}-label.png", ann_label)
    _write_bytes(folder / f"{stem}-box.txt", box_lines(ann_meshes, names, K).encode())
    _write_mat(folder / f"{stem}-meta.mat", meta_fields(cls, K, written, world_from_camera,
                                                         vertmap(ann_depth, ann_label, K, cls, written)))
    key = (seq, frame)
    report["objects"][key] = cls
    report["camera_from_object"][key] = true_poses
    report["world_from_camera"][key] = world_from_camera
    report["depth_m"][key] = depth
    report["label"][key] = label


def write_image_sets(root: Path, frames: Mapping[int, Sequence[int]]) -> dict[str, list[tuple[int, int]]]:
    """Write ``image_sets/{train,val,keyframe}.txt`` splitting by video as the real dataset does.

    ``train``: every frame of videos outside 0048-0059; ``val``: every frame of videos 0048-0059;
    ``keyframe``: every other frame (1, 3, ...) of those validation videos, a subset of ``val``.
    """
    sets: dict[str, list[tuple[int, int]]] = {"train": [], "val": [], "keyframe": []}
    for seq in sorted(frames):
        pairs = [(seq, f) for f in frames[seq]]
        if is_validation_video(seq):
            sets["val"] += pairs
            sets["keyframe"] += pairs[::2]
        else:
            sets["train"] += pairs
    folder = root / "image_sets"
    folder.mkdir(parents=True, exist_ok=True)
    for name, pairs in sets.items():
        _write_bytes(folder / f"{name}.txt", "".join(f"{s:04d}/{f:06d}\n" for s, f in pairs).encode())
    return sets


__all__ = [
    "FACTOR_DEPTH", "default_models", "write_models", "raycast_depth",
    "table_depth", "perturbation_matrix", "write_fixture", "write_image_sets",
]
