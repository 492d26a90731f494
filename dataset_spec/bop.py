"""The BOP scene layout that ``xsection scenes`` writes, its records, its 16-bit scales, and a reader.

Layout (``DIR`` the output folder, ``<split>`` the config's ``scenes.split``, ids zero-padded to six digits)::

    DIR/models/obj_<obj_id>.ply          each object's mesh in millimetres, in the frame it is rendered in
    DIR/models/models_info.json          obj_id -> diameter, min_x/y/z, size_x/y/z (mm)
    DIR/<split>/<scene_id>/
        scene_camera.json                im_id -> cam_K (9 floats, row-major), depth_scale, cam_R_w2c (9 floats),
                                         cam_t_w2c (3 floats, mm), thickness_scale, back_depth_scale
        scene_gt.json                    im_id -> [{cam_R_m2c (9 floats), cam_t_m2c (3 floats, mm), obj_id}, ...]
        scene_gt_info.json               im_id -> [{bbox_obj, bbox_visib ([x, y, w, h] px), px_count_all,
                                         px_count_valid, px_count_visib, visib_fract}, ...]
        scene_gt_coco.json               COCO instances: one annotation per visible object, RLE of mask_visib,
                                         category_id = obj_id
        rgb/<im_id>.png                  (H, W, 3) uint8 sRGB
        depth/<im_id>.png                (H, W) uint16, depth_mm = value * depth_scale (planar z), 0 = none
        mask/<im_id>_<gt_idx>.png        (H, W) uint8 {0, 255}: object gt_idx's whole silhouette (amodal)
        mask_visib/<im_id>_<gt_idx>.png  (H, W) uint8 {0, 255}: its visible pixels
        thickness/<im_id>.png            (H, W) uint16, thickness_mm = value * thickness_scale
        back_depth/<im_id>.png           (H, W) uint16, back_depth_mm = value * back_depth_scale: where the ray
                                         leaves the first object it enters (depth + thickness)
        layers/<im_id>_<l>_in.png        with ``render.layers: L`` > 1 only, l = 0 .. L - 1 (six digits):
        layers/<im_id>_<l>_out.png       (H, W) uint16, mm = value * layers_scale: the l-th solid interval
                                         (entry, exit planar z) along the pixel's ray through all matter
                                         (every object and the support plane's 2 cm slab), 0 where the ray has
                                         fewer than l + 1 intervals; scene_camera.json then also holds
                                         ``num_layers`` (L) and ``layers_scale``

Conventions (the same as ``camera.py``'s, in BOP's units): OpenCV camera axes, pixel centres at integer
coordinates; ``cam_R_m2c``, ``cam_t_m2c`` map a model point ``x`` (mm) to the camera frame,
``R @ x + t`` (mm); ``cam_R_w2c``, ``cam_t_w2c`` likewise map world points. The ``gt_idx``-th entry of
``scene_gt.json``, of ``scene_gt_info.json`` and the ``gt_idx`` of the mask names are one object instance; an
object may appear several times in a scene (same ``obj_id``). The visible masks of an image are a partition:
no pixel belongs to two of them, and each is exactly the render's instance pass of that object. ``mask``
contains ``mask_visib``. ``px_count_all`` counts the amodal mask's pixels in the frame, ``px_count_visib`` the
visible ones, ``px_count_valid`` the visible ones with depth, and ``visib_fract = px_count_visib /
px_count_all`` (0 when the object lies outside the frame). An empty box is ``[-1, -1, -1, -1]``.

The extras (``thickness/``, ``back_depth/``, ``layers/``) hold values on the pixels of annotated objects
(``scene_gt``: the union of the visible masks) only; 0 elsewhere (the support plane and the background). Their scale is ``EXTRA_SCALE_MM`` (0.05 mm per unit unless
the config says otherwise): the rounding error is at most half a unit, 0.025 mm, so a value round-trips within
0.1 mm, up to 65535 units (3.27675 m at 0.05 mm). The layers share that scale (``layers_scale``). On every
object pixel with a back depth, layer 0 is the object's own interval: its entry equals the depth and its exit
the back depth to within the PNGs' rounding (:data:`LAYER0_TOLERANCE_UNITS`), since objects never interpenetrate
and rest a little (0.1 mm) above the plane; later intervals are ordered
(entry <= exit <= next entry), with zeros only after the last one.

Layout version (the manifest's ``layout_version``, :data:`LAYOUT_VERSION`): 2 adds ``layers/`` and its
``scene_camera.json`` keys; a folder of version 1 (no key) has none, and reads and validates as before.

Sixteen-bit range rule: a value that does not fit in 16 bits at its scale is **refused**
(:class:`BopError`, naming the image and the scale that would hold it) for the depth of a rendered surface and
for every extra; the run stops before that image's scene is written, and a coarser scale in the config
(``scenes.depth_scale_mm``, ``scenes.extra_scale_mm``) fixes it. Only the depth of the background frame behind
the rendered surfaces (a backdrop, not an annotated surface) is stored as 0 (no measurement) where it is out of
range, as a depth sensor reports a surface beyond its range. Depth is the exact render (no sensor noise).

:func:`read_scene` reads a scene folder back into arrays (K, poses in metres, masks, depth in mm); it needs
only ``json``, NumPy and OpenCV.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from xsection_toolkit.dataset_spec.camera import invert_rigid

#: Depth PNG unit in millimetres (``depth_scale``): 0.1 mm, range 6.5535 m, rounding error 0.05 mm.
DEPTH_SCALE_MM = 0.1
#: Unit of the thickness and back-depth PNGs in millimetres: 0.05 mm, range 3.27675 m.
EXTRA_SCALE_MM = 0.05
UINT16_MAX = 65535

MODELS_DIR = "models"
MODELS_INFO = "models_info.json"
SCENE_CAMERA = "scene_camera.json"
SCENE_GT = "scene_gt.json"
SCENE_GT_INFO = "scene_gt_info.json"
SCENE_GT_COCO = "scene_gt_coco.json"
RGB_DIR, DEPTH_DIR, MASK_DIR, MASK_VISIB_DIR = "rgb", "depth", "mask", "mask_visib"
THICKNESS_DIR, BACK_DEPTH_DIR, LAYERS_DIR = "thickness", "back_depth", "layers"
#: Version of this layout, the manifest's ``layout_version`` (2: ``layers/``).
LAYOUT_VERSION = 2
#: ``num_layers`` a reader accepts (each layer is two full-frame images).
MAX_LAYERS = 64
#: Layer 0 against depth / back depth: at most this many PNG units of the coarser of the two scales apart (each
#: value is rounded to half a unit of its own scale).
LAYER0_TOLERANCE_UNITS = 1.0
#: The per-image folders of a scene, in the order they are written.
IMAGE_DIRS = (RGB_DIR, DEPTH_DIR, MASK_DIR, MASK_VISIB_DIR, THICKNESS_DIR, BACK_DEPTH_DIR)
EMPTY_BOX = [-1, -1, -1, -1]


class BopError(ValueError):
    """A value the BOP layout cannot hold (16-bit overflow) or a scene folder that breaks it."""


def scene_dir(root: Path | str, split: str, scene_id: int) -> Path:
    """``root/<split>/<scene_id:06d>``."""
    return Path(root) / split / f"{int(scene_id):06d}"


def image_name(im_id: int) -> str:
    """``<im_id:06d>.png``, the name of an image in ``rgb/``, ``depth/``, ``thickness/`` and ``back_depth/``."""
    return f"{int(im_id):06d}.png"


def mask_name(im_id: int, gt_idx: int) -> str:
    """``<im_id:06d>_<gt_idx:06d>.png``, the name of an object's mask in ``mask/`` and ``mask_visib/``."""
    return f"{int(im_id):06d}_{int(gt_idx):06d}.png"


def layer_name(im_id: int, layer: int, end: str) -> str:
    """``<im_id:06d>_<layer:06d>_<end>.png`` (``end`` ``"in"`` or ``"out"``), a file of ``layers/``."""
    if end not in ("in", "out"):
        raise ValueError(f"layer end {end!r}: 'in' or 'out'")
    return f"{int(im_id):06d}_{int(layer):06d}_{end}.png"


def model_path(root: Path | str, obj_id: int) -> Path:
    """``root/models/obj_<obj_id:06d>.ply``."""
    return Path(root) / MODELS_DIR / f"obj_{int(obj_id):06d}.ply"


def to_uint16(values_mm: np.ndarray, scale_mm: float, where: str, clip_to_zero: bool = False) -> np.ndarray:
    """(H, W) float millimetres -> (H, W) uint16 units of ``scale_mm`` (rounded to nearest; 0 stays 0).

    A value above ``UINT16_MAX`` units (or negative, or not finite) raises :class:`BopError` naming ``where``
    and the smallest scale that holds it, unless ``clip_to_zero``: then it is stored as 0 (no measurement).
    """
    v = np.asarray(values_mm, dtype=np.float64)
    units = np.round(np.where(np.isfinite(v), v, -1.0) / scale_mm)
    bad = (units > UINT16_MAX) | (units < 0)
    if bad.any():
        if not clip_to_zero:
            worst = float(np.nanmax(np.where(np.isfinite(v), np.abs(v), np.inf)))
            need = worst / UINT16_MAX
            raise BopError(f"{where}: {int(bad.sum())} px do not fit 16 bits at {scale_mm} mm per unit (largest "
                           f"{worst:.1f} mm); a scale of at least {need:.4f} mm per unit holds them")
        units[bad] = 0
    return units.astype(np.uint16)


def camera_record(K: np.ndarray, world_from_camera: np.ndarray, depth_scale_mm: float,
                  extra_scale_mm: float, num_layers: int = 1) -> dict:
    """The ``scene_camera.json`` entry of an image.

    K : (3, 3) float64 px; world_from_camera : (4, 4) float64 rigid, metres; scales in mm per PNG unit;
    num_layers : L of ``layers/`` (1: no layers, and no layer keys).
    """
    cam_from_world = invert_rigid(world_from_camera, "world_from_camera")
    record = {"cam_K": np.asarray(K, dtype=np.float64).reshape(9).tolist(), "depth_scale": float(depth_scale_mm),
              "cam_R_w2c": cam_from_world[:3, :3].reshape(9).tolist(),
              "cam_t_w2c": (cam_from_world[:3, 3] * 1000.0).tolist(),
              "thickness_scale": float(extra_scale_mm), "back_depth_scale": float(extra_scale_mm)}
    if num_layers > 1:
        record.update(num_layers=int(num_layers), layers_scale=float(extra_scale_mm))
    return record


def layer_images(im_id: int, layers_mm: np.ndarray, scale_mm: float, where: str) -> dict[str, np.ndarray]:
    """The ``layers/`` PNGs of one image: relative path -> (H, W) uint16, from ``layers_mm`` (L, 2, H, W) mm
    (entry, exit per layer; 0 = no interval), by :func:`to_uint16` (a value that overflows is refused)."""
    out = {}
    for k, pair in enumerate(np.asarray(layers_mm)):
        for end, values in zip(("in", "out"), pair):
            out[f"{LAYERS_DIR}/{layer_name(im_id, k, end)}"] = to_uint16(values, scale_mm, f"{where}: layer {k} {end}")
    return out


def gt_record(camera_from_model: np.ndarray, obj_id: int) -> dict:
    """The ``scene_gt.json`` entry of an object instance; camera_from_model : (4, 4) float64 rigid, metres."""
    T = np.asarray(camera_from_model, dtype=np.float64)
    return {"cam_R_m2c": T[:3, :3].reshape(9).tolist(), "cam_t_m2c": (T[:3, 3] * 1000.0).tolist(),
            "obj_id": int(obj_id)}


def mask_box(mask: np.ndarray) -> list[int]:
    """``[x, y, w, h]`` px of a (H, W) bool mask's pixels (w, h counted in pixels), ``EMPTY_BOX`` if empty."""
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    if not rows.size:
        return list(EMPTY_BOX)
    return [int(cols[0]), int(rows[0]), int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1)]


def gt_info_record(amodal: np.ndarray, visible: np.ndarray, depth_mm: np.ndarray) -> dict:
    """The ``scene_gt_info.json`` entry of an object instance.

    amodal, visible : (H, W) bool silhouettes (whole, visible); depth_mm : (H, W) the stored depth, 0 = none.
    """
    n_all, n_visib = int(amodal.sum()), int(visible.sum())
    return {"bbox_obj": mask_box(amodal), "bbox_visib": mask_box(visible), "px_count_all": n_all,
            "px_count_valid": int((visible & (depth_mm > 0)).sum()), "px_count_visib": n_visib,
            "visib_fract": float(n_visib / n_all) if n_all else 0.0}


def models_info_record(vertices_mm: np.ndarray) -> dict:
    """The ``models_info.json`` entry of a model: (V, 3) vertices in mm -> diameter (the largest distance of
    two vertices), min_x/y/z and size_x/y/z (the axis-aligned box), all mm."""
    from scipy.spatial import ConvexHull
    from scipy.spatial.distance import pdist

    v = np.asarray(vertices_mm, dtype=np.float64)
    try:  # the farthest pair lies on the hull: a few hundred points instead of all vertices
        hull = v[ConvexHull(v).vertices]
    except Exception:  # noqa: BLE001 - a flat or degenerate model: every vertex
        hull = v
    lo, hi = v.min(axis=0), v.max(axis=0)
    return {"diameter": float(pdist(hull).max()) if len(hull) > 1 else 0.0,
            "min_x": float(lo[0]), "min_y": float(lo[1]), "min_z": float(lo[2]),
            "size_x": float(hi[0] - lo[0]), "size_y": float(hi[1] - lo[1]), "size_z": float(hi[2] - lo[2])}


def rle(mask: np.ndarray) -> dict:
    """COCO RLE (pycocotools, ``counts`` as text) of a (H, W) bool mask."""
    from pycocotools import mask as mask_utils

    encoded = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": [int(s) for s in encoded["size"]], "counts": encoded["counts"].decode("ascii")}


def coco_record(images: list[dict], obj_names: dict[int, str]) -> dict:
    """``scene_gt_coco.json`` of a scene.

    images : one dict per image with ``im_id``, ``width``, ``height`` and ``objects``, a list of
    ``(obj_id, visible (H, W) bool)`` in gt order; obj_names : obj_id -> name. Objects with no visible pixel
    get no annotation (nothing to segment).
    """
    from pycocotools import mask as mask_utils

    out = {"info": {"description": "BOP scene (xsection scenes)"}, "licenses": [],
           "categories": [{"id": int(i), "name": n, "supercategory": "object"} for i, n in sorted(obj_names.items())],
           "images": [], "annotations": []}
    for im in images:
        out["images"].append({"id": int(im["im_id"]), "file_name": f"{RGB_DIR}/{image_name(im['im_id'])}",
                              "width": int(im["width"]), "height": int(im["height"])})
        for obj_id, visible in im["objects"]:
            if not visible.any():
                continue
            seg = rle(visible)
            coded = {"size": seg["size"], "counts": seg["counts"].encode("ascii")}
            out["annotations"].append({
                "id": len(out["annotations"]), "image_id": int(im["im_id"]), "category_id": int(obj_id),
                "iscrowd": 0, "segmentation": seg, "area": int(mask_utils.area(coded)),
                "bbox": [int(round(c)) for c in mask_utils.toBbox(coded)]})
    return out


# ---------------------------------------------------------------------------------------------- reading


@dataclass
class BopImage:
    """One image of a scene read back.

    im_id : int; K : (3, 3) float64 px; depth_scale : float mm per unit; world_from_camera : (4, 4) float64
    metres, or None where ``scene_camera.json`` gives no world pose; obj_ids : (N,) int, in gt order;
    camera_from_model : (N, 4, 4) float64 rigid, metres; info : the ``scene_gt_info.json`` entries (or empty).
    """

    folder: Path
    im_id: int
    K: np.ndarray
    depth_scale: float
    world_from_camera: np.ndarray | None
    obj_ids: np.ndarray
    camera_from_model: np.ndarray
    info: list = field(default_factory=list)
    camera: dict = field(default_factory=dict)

    def rgb(self) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""
        return _read_png(self.folder / RGB_DIR / image_name(self.im_id), cv2.IMREAD_COLOR)[..., ::-1].copy()

    def depth_mm(self) -> np.ndarray:
        """(H, W) float64 planar depth in mm (0 = none)."""
        return _read_png(self.folder / DEPTH_DIR / image_name(self.im_id)).astype(np.float64) * self.depth_scale

    def masks(self, visible: bool = True) -> np.ndarray:
        """(N, H, W) bool: ``mask_visib`` (``visible``) or the amodal ``mask`` of each object, in gt order."""
        folder = self.folder / (MASK_VISIB_DIR if visible else MASK_DIR)
        return np.stack([_read_png(folder / mask_name(self.im_id, k)) > 127 for k in range(len(self.obj_ids))])

    def extra_mm(self, name: str) -> np.ndarray:
        """(H, W) float64 mm of an extra (``"thickness"`` or ``"back_depth"``)."""
        scale = self.camera.get(f"{name}_scale", EXTRA_SCALE_MM)
        return _read_png(self.folder / name / image_name(self.im_id)).astype(np.float64) * scale

    @property
    def num_layers(self) -> int:
        """L of the image's ``layers/`` (``scene_camera.json``'s ``num_layers``); 0 when it has none.

        Raises :class:`BopError` naming the file and the field for a value that is not an integer in
        2 .. :data:`MAX_LAYERS`."""
        n = self.camera.get("num_layers")
        if n is None:
            return 0
        if isinstance(n, bool) or not isinstance(n, int) or not 2 <= n <= MAX_LAYERS:
            raise BopError(f"{self.folder / SCENE_CAMERA}: image {self.im_id}: field 'num_layers': {n!r} is not an "
                           f"integer in 2..{MAX_LAYERS}")
        return n

    def layers_mm(self) -> np.ndarray | None:
        """(L, 2, H, W) float64 mm: (entry, exit) planar z of each solid interval, 0 = none; None without layers.

        Raises :class:`BopError` for a missing or unreadable layer image, one of another size than the depth
        image, or a ``layers_scale`` that is not a positive number."""
        n = self.num_layers
        if not n:
            return None
        scale = self.camera.get("layers_scale")
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not 0 < scale < 1e3:
            raise BopError(f"{self.folder / SCENE_CAMERA}: image {self.im_id}: field 'layers_scale': {scale!r} is "
                           f"not a positive number (mm per unit)")
        shape = _read_png(self.folder / DEPTH_DIR / image_name(self.im_id)).shape
        out = np.zeros((n, 2, *shape), np.float64)
        for k in range(n):
            for e, end in enumerate(("in", "out")):
                path = self.folder / LAYERS_DIR / layer_name(self.im_id, k, end)
                png = _read_png(path)
                if png.shape != shape or png.dtype != np.uint16:
                    raise BopError(f"{path}: {png.dtype} {png.shape}, expected uint16 {shape} (the depth image's)")
                out[k, e] = png * float(scale)
        return out


def _read_png(path: Path, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    image = cv2.imread(str(path), flags) if path.is_file() else None  # no OpenCV warning for a missing file
    if image is None:
        raise BopError(f"{path}: missing or unreadable image")
    return image


def _rigid(R9, t_mm) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(R9, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(t_mm, dtype=np.float64) / 1000.0
    return T


def read_scene(folder: Path | str) -> list[BopImage]:
    """The images of a BOP scene folder (``scene_camera.json``, ``scene_gt.json``, optional
    ``scene_gt_info.json``), sorted by image id; images are read when asked for (:class:`BopImage`)."""
    folder = Path(folder)

    def load(name: str, required: bool = True) -> dict:
        path = folder / name
        if not path.exists():
            if required:
                raise BopError(f"{path}: missing")
            return {}
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise BopError(f"{path}: not JSON ({exc})") from exc

    cameras, gts, infos = load(SCENE_CAMERA), load(SCENE_GT), load(SCENE_GT_INFO, required=False)
    images = []
    for key in sorted(cameras, key=int):
        cam, gt = cameras[key], gts.get(key, [])
        w2c = None
        if "cam_R_w2c" in cam and "cam_t_w2c" in cam:
            w2c = invert_rigid(_rigid(cam["cam_R_w2c"], cam["cam_t_w2c"]), f"{folder}: image {key}: cam_R_w2c")
        poses = np.array([_rigid(g["cam_R_m2c"], g["cam_t_m2c"]) for g in gt]).reshape(-1, 4, 4)
        images.append(BopImage(folder, int(key), np.asarray(cam["cam_K"], dtype=np.float64).reshape(3, 3),
                               float(cam.get("depth_scale", 1.0)), w2c,
                               np.array([int(g["obj_id"]) for g in gt], dtype=np.int64), poses,
                               infos.get(key, []), cam))
    return images


def read_models_info(root: Path | str) -> dict[int, dict]:
    """``root/models/models_info.json`` as obj_id -> record (mm)."""
    path = Path(root) / MODELS_DIR / MODELS_INFO
    return {int(k): v for k, v in json.loads(path.read_text()).items()}


def check_scene(folder: Path | str) -> list[str]:
    """Problems of a scene folder written by the toolkit (empty: none): every image's masks are present, the
    visible masks are a partition inside the amodal ones, and the info counts match the masks."""
    problems = []
    for im in read_scene(folder):
        where = f"{folder}: image {im.im_id}"
        try:
            visib, amodal = im.masks(True), im.masks(False)
        except BopError as exc:
            problems.append(str(exc))
            continue
        if visib.size and (visib.sum(axis=0) > 1).any():
            problems.append(f"{where}: visible masks overlap (not a partition)")
        if (visib & ~amodal).any():
            problems.append(f"{where}: a visible mask reaches outside its amodal mask")
        for k, info in enumerate(im.info):
            if info.get("px_count_visib") != int(visib[k].sum()) or info.get("px_count_all") != int(amodal[k].sum()):
                problems.append(f"{where}: object {k}: pixel counts differ from its masks")
        try:
            problems += layer_problems(im, visib.any(axis=0) if visib.size else None)
        except BopError as exc:
            problems.append(str(exc))
    return problems


def layer_problems(im: BopImage, on_objects: np.ndarray | None = None) -> list[str]:
    """Problems of an image's ``layers/`` (empty: none, or no layers): every interval has entry <= exit and a
    positive entry, intervals follow each other in order (exit <= next entry) with zeros only after the last,
    nothing lies outside the objects' pixels ``on_objects`` (H, W) bool (the union of the visible masks), and on
    every pixel with a back depth layer 0 is the depth and the back depth (:data:`LAYER0_TOLERANCE_UNITS`)."""
    layers = im.layers_mm()
    if layers is None:
        return []
    where = f"{im.folder / LAYERS_DIR}: image {im.im_id}"
    entry, exit_ = layers[:, 0], layers[:, 1]  # (L, H, W) mm
    present = (entry > 0) | (exit_ > 0)
    problems = []
    bad = present & ((entry > exit_) | (entry <= 0))
    if bad.any():
        problems.append(f"{where}: {int(bad.sum())} intervals with entry > exit or no entry (layers "
                        f"{np.flatnonzero(bad.any(axis=(1, 2))).tolist()})")
    crossed = present[1:] & present[:-1] & (entry[1:] < exit_[:-1])
    if crossed.any():
        problems.append(f"{where}: intervals out of order or overlapping on {int(crossed.any(axis=0).sum())} px")
    gap = present[1:] & ~np.logical_and.accumulate(present, axis=0)[:-1]
    if gap.any():
        problems.append(f"{where}: an interval after an empty one on {int(gap.any(axis=0).sum())} px (zeros must "
                        f"follow the last)")
    if on_objects is not None:
        outside = present.any(axis=0) & ~on_objects
        if outside.any():
            problems.append(f"{where}: intervals on {int(outside.sum())} px outside every visible mask (the layers "
                            f"are stored on object pixels only)")
    back = im.extra_mm(BACK_DEPTH_DIR)
    has_back = back > 0
    depth = im.depth_mm()
    scale_in = max(im.depth_scale, float(im.camera["layers_scale"]))
    scale_out = max(float(im.camera.get("back_depth_scale", EXTRA_SCALE_MM)), float(im.camera["layers_scale"]))
    off = has_back & ((np.abs(entry[0] - depth) > LAYER0_TOLERANCE_UNITS * scale_in) |
                      (np.abs(exit_[0] - back) > LAYER0_TOLERANCE_UNITS * scale_out))
    if off.any():
        worst = float(max(np.abs(entry[0] - depth)[off].max(), np.abs(exit_[0] - back)[off].max()))
        problems.append(f"{where}: layer 0 differs from depth / back_depth on {int(off.sum())} of "
                        f"{int(has_back.sum())} object px (worst {worst:.2f} mm)")
    return problems


def check_layout(root: Path | str, manifest: dict) -> list[str]:
    """Problems of a BOP folder whose manifest (``format: bop``) lists its written scenes: a layout version this
    reader understands, each scene folder exists with its records and passes :func:`check_scene`, and every listed
    object has its model."""
    root = Path(root)
    version = manifest.get("layout_version", 1)
    if version not in range(1, LAYOUT_VERSION + 1):
        return [f"{root / 'manifest.json'}: field 'layout_version': {version!r}, this reader understands 1 to "
                f"{LAYOUT_VERSION}"]
    problems = []
    for obj_id in manifest.get("obj_ids", {}):
        if not model_path(root, int(obj_id)).exists():
            problems.append(f"{model_path(root, int(obj_id))}: missing")
    for scene_id in manifest.get("scenes_written", []):
        folder = scene_dir(root, manifest["split"], scene_id)
        try:
            problems += check_scene(folder)
        except BopError as exc:
            problems.append(str(exc))
    return problems
