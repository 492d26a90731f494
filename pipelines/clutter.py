"""Clutter: distractor objects around and in front of a synthetic sample's target, and its occlusion.

The random numbers come from :func:`~xsection_toolkit.pipelines.plan.plan_clutter` (pure, per sample); this
module turns them into poses with the meshes' sizes and resting poses, and estimates the occluded fraction of
a placement from projected convex hulls (no render), so the search for a placement near the drawn goal costs
milliseconds. The figure stored with a sample is always the one measured on the render (visible against amodal
pixels, :func:`occluded_fraction`).

Geometry: the target's bounding-box centre is at the world origin (as without clutter); every object has a
bounding sphere about its bounding-box centre (radius ``r``), and no two spheres of a placement intersect, so
objects never interpenetrate (on a support plane the test is on the footprints instead: circles about the
vertical axis through the centre, which lets short occluders stand close to tall targets). An occluder sits between the target and the camera, its sphere in front of the
target's; a context object sits beside the target. With a support plane (z up) the target and the distractors
rest on the plane ``z = plane_z`` (``REST_GAP_M`` above it) in one of their stable poses (trimesh's quasi-static estimate) turned by a
random yaw, and the camera must look from above it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from xsection_toolkit.dataset_spec.camera import invert_rigid, transform_points
from xsection_toolkit.dataset_spec.config import ConfigError
from xsection_toolkit.dataset_spec.files import write_bytes_atomic
from xsection_toolkit.pipelines.objects import REPAIR_DEFAULT, check_models, default_cache_dir
from xsection_toolkit.pipelines.plan import ClutterDraw, plan_clutter
from xsection_toolkit.pipelines.sources import load_object_source

#: Nearest distance in metres between the camera and a distractor's bounding sphere.
MIN_CAMERA_CLEARANCE_M = 0.05
#: Support plane: a thin box, metres (side, thickness); large enough to fill the crop's background below the horizon.
PLANE_SIZE_M, PLANE_THICKNESS_M = 2.0, 0.02
PLANE_COLOR = (0.55, 0.45, 0.35)
#: Height of resting objects above the plane, metres: coplanar faces would leave the order of the plane's top and
#: an object's bottom along a grazing ray to chance.
REST_GAP_M = 1e-4
#: Longest side of the low-resolution image the projected estimate is drawn in, pixels.
ESTIMATE_PX = 64


@dataclass
class MeshInfo:
    """What placement needs of a mesh: vertices (V, 3) float64 m, bounding-box centre (3,), bounding radius (m)
    about it (unscaled), and its stable resting rotations (S, 3, 3) with their probabilities (S,)."""

    vertices: np.ndarray
    centre: np.ndarray
    radius: float
    rest_rotations: np.ndarray
    rest_probabilities: np.ndarray


def mesh_info(mesh, rest_poses: bool = True) -> MeshInfo:
    """:class:`MeshInfo` of a trimesh mesh (stable poses from the centre of mass, deterministic; with
    ``rest_poses`` False only the identity, which saves their cost, about 0.5 s for a few thousand faces).

    ``vertices`` are those of the convex hull: they bound the same silhouettes, footprints and radii, and
    projecting them is what the placement search does many times per sample.
    """
    try:
        verts = np.asarray(mesh.convex_hull.vertices, dtype=np.float64)
    except Exception:  # noqa: BLE001 - a degenerate (flat) mesh: all of its vertices
        verts = np.asarray(mesh.vertices, dtype=np.float64)
    centre = np.asarray(mesh.bounds).mean(axis=0)
    radius = float(np.linalg.norm(verts - centre, axis=1).max())
    if not rest_poses:
        return MeshInfo(verts, centre, radius, np.eye(3)[None], np.ones(1))
    try:
        transforms, prob = mesh.compute_stable_poses(n_samples=1, threshold=0.0)
    except Exception:  # noqa: BLE001 - a degenerate hull: rest on the original bottom
        transforms, prob = np.eye(4)[None], np.ones(1)
    if len(transforms) == 0:
        transforms, prob = np.eye(4)[None], np.ones(1)
    prob = np.asarray(prob, dtype=np.float64)
    prob = prob / prob.sum() if prob.sum() > 0 else np.full(len(prob), 1 / len(prob))
    return MeshInfo(verts, centre, radius, np.asarray(transforms)[:, :3, :3], prob)


def _yaw(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _pose(R: np.ndarray, scale: float, info: MeshInfo, position: np.ndarray) -> np.ndarray:
    """(4, 4) world_from_object that puts the mesh's bounding-box centre at ``position`` with rotation R x scale."""
    T = np.eye(4)
    T[:3, :3] = R * scale
    T[:3, 3] = position - T[:3, :3] @ info.centre
    return T


def _rest_rotation(info: MeshInfo, u: float, yaw: float) -> np.ndarray:
    k = min(int(np.searchsorted(np.cumsum(info.rest_probabilities), u, side="right")), len(info.rest_probabilities) - 1)
    return _yaw(yaw) @ info.rest_rotations[k]


@dataclass
class Placement:
    """One realised clutter placement.

    target_pose : (4, 4) world_from_object of the target (its bounding-box centre at the origin).
    distractors : list of (source object id, (4, 4) world_from_object, material dict).
    plane_z : float or None, height of the support plane's top (m).
    estimate : float, projected occluded fraction of the target in [0, 1].
    camera_above : bool, False when the view's camera is not above the support plane (``MIN_CAMERA_CLEARANCE_M``):
        such a view cannot show the target on the plane and is drawn again.
    """

    target_pose: np.ndarray
    distractors: list = field(default_factory=list)
    plane_z: float | None = None
    estimate: float = 0.0
    plane_hue: float = 0.0
    camera_above: bool = True


def place(draw: ClutterDraw, target_pose: np.ndarray, target: MeshInfo, sources: list[MeshInfo],
          world_from_camera: np.ndarray, support_plane: bool) -> Placement:
    """Poses of a drawn placement (distractors whose sphere would meet another's or the camera are left out).

    ``target_pose`` is the plan's world_from_object without the centring (rotation x scale); on a support plane
    its rotation is replaced by a resting pose of the same scale.
    """
    scale_t = float(np.cbrt(abs(np.linalg.det(target_pose[:3, :3]))))
    eye = world_from_camera[:3, 3]
    if support_plane:
        R_t = _rest_rotation(target, draw.target_rest_u, draw.target_yaw)
        pose_t = _pose(R_t, scale_t, target, np.zeros(3))
        plane_z = float(transform_points(pose_t, target.vertices)[:, 2].min()) - REST_GAP_M
    else:
        pose_t = _pose(target_pose[:3, :3] / scale_t, scale_t, target, np.zeros(3))
        plane_z = None
    r_t = target.radius * scale_t
    if support_plane:  # footprint radius about the vertical through the bounding-box centre
        r_t = float(np.linalg.norm(transform_points(pose_t, target.vertices)[:, :2], axis=1).max())
    dist = float(np.linalg.norm(eye))
    to_cam = eye / dist
    x_c, y_c = world_from_camera[:3, 0], world_from_camera[:3, 1]
    spheres = [(np.zeros(2 if support_plane else 3), r_t)]
    out = Placement(pose_t, [], plane_z, 0.0, draw.plane_hue,
                    plane_z is None or bool(eye[2] > plane_z + MIN_CAMERA_CLEARANCE_M))
    for d in draw.distractors:
        sid = min(int(d.object_u * len(sources)), len(sources) - 1)
        info = sources[sid]
        r_k = info.radius * d.scale
        reach = r_t + r_k
        if support_plane:
            R = _rest_rotation(info, d.rest_u, d.yaw)
            rested = ((R * d.scale) @ (info.vertices - info.centre).T).T
            lift = -float(rested[:, 2].min())
            r_k = float(np.linalg.norm(rested[:, :2], axis=1).max())
            reach = r_t + r_k
            ground = np.array([eye[0], eye[1], 0.0])
            g_dist = float(np.linalg.norm(ground))
            g = ground / g_dist if g_dist > 1e-9 else np.array([1.0, 0.0, 0.0])
            g_perp = np.array([-g[1], g[0], 0.0])
            far = g_dist - r_k - MIN_CAMERA_CLEARANCE_M
            if d.front and far > reach:
                xy = g * (reach + d.depth_u * (far - reach)) + g_perp * d.lateral[0] * reach
            else:
                xy = reach * np.array([d.lateral[0], d.lateral[1], 0.0])
            centre = np.array([xy[0], xy[1], plane_z + REST_GAP_M + lift])
        else:
            R = d.rotation
            far = dist - r_k - MIN_CAMERA_CLEARANCE_M
            if d.front and far > reach:
                ahead = reach + d.depth_u * (far - reach)
                # Offset in the distractor's depth plane, in units of the target's image radius there plus its own.
                centre = to_cam * ahead + (x_c * d.lateral[0] + y_c * d.lateral[1]) * (r_t * (dist - ahead) / dist + r_k)
            else:
                centre = to_cam * (2 * d.depth_u - 1) * reach + (x_c * d.lateral[0] + y_c * d.lateral[1]) * reach
        if np.linalg.norm(centre - eye) < r_k + MIN_CAMERA_CLEARANCE_M:
            continue
        key = centre[:2] if support_plane else centre  # footprints on a plane, spheres in free space
        if any(np.linalg.norm(key - c) < r + r_k for c, r in spheres):
            continue
        spheres.append((key, r_k))
        out.distractors.append((sid, _pose(R, d.scale, info, centre), d.material))
    return out


def _hull_mask(points_px: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    mask = np.zeros(shape, np.uint8)
    if len(points_px) >= 3:
        hull = cv2.convexHull(np.round(points_px * 16).astype(np.int32))
        cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


def projected_occlusion(placement: Placement, target: MeshInfo, sources: list[MeshInfo], K: np.ndarray,
                        world_from_camera: np.ndarray) -> float:
    """Occluded fraction of the target estimated from projected convex hulls, in [0, 1].

    Each object is its projected vertices' hull (an over-estimate for concave shapes); a distractor whose
    bounding-box centre is nearer to the camera than the target's hides the target where the hulls overlap.
    Drawn in a small image over the target's hull box, so it costs well under a millisecond per object.
    """
    cam_from_world = invert_rigid(world_from_camera, "world_from_camera")

    def project(pose, info):
        pts = transform_points(cam_from_world @ pose, info.vertices)
        pts = pts[pts[:, 2] > 1e-3]
        return (K[:2, :2] @ (pts[:, :2] / pts[:, 2:3]).T).T + K[:2, 2], float(transform_points(cam_from_world @ pose, info.centre[None])[0, 2])

    uv_t, z_t = project(placement.target_pose, target)
    lo, hi = uv_t.min(axis=0), uv_t.max(axis=0)
    s = ESTIMATE_PX / max(float((hi - lo).max()), 1e-6)
    shape = (int(np.ceil((hi[1] - lo[1]) * s)) + 2, int(np.ceil((hi[0] - lo[0]) * s)) + 2)
    amodal = _hull_mask((uv_t - lo) * s, shape)
    hidden = np.zeros(shape, bool)
    for sid, pose, _ in placement.distractors:
        uv, z = project(pose, sources[sid])
        if z < z_t and len(uv):
            hidden |= _hull_mask((uv - lo) * s, shape)
    area = amodal.sum()
    return float((amodal & hidden).sum() / area) if area else 0.0


def occluded_fraction(visible: np.ndarray, amodal: np.ndarray) -> float:
    """``1 - visible / amodal`` pixels of one object, in [0, 1] (0 for an empty amodal mask).

    visible, amodal : (H, W) bool full-frame silhouettes of the object, without and with its occluders removed.
    """
    area = int(np.count_nonzero(amodal))
    return float(1.0 - np.count_nonzero(visible & amodal) / area) if area else 0.0


def plane_mesh_path(cache_dir: Path) -> Path:
    """A PLY box ``PLANE_SIZE_M`` square, ``PLANE_THICKNESS_M`` thick, top face at z = 0 (written once)."""
    import trimesh

    path = Path(cache_dir) / f"support_plane_{PLANE_SIZE_M:g}x{PLANE_THICKNESS_M:g}.ply"
    if not path.exists():
        box = trimesh.creation.box(extents=(PLANE_SIZE_M, PLANE_SIZE_M, PLANE_THICKNESS_M))
        box.apply_translation((0, 0, -PLANE_THICKNESS_M / 2))
        path.parent.mkdir(parents=True, exist_ok=True)
        # Jobs filling one cache at once each write their own temporary file; 0644: other users' jobs read it.
        write_bytes_atomic(path, box.export(file_type="ply"), per_thread=True, mode=0o644)
    return path


class ClutterPlanner:
    """The distractors of a config's samples: their objects, the support plane, and each sample's placement.

    config : the validated dataset config (its ``clutter`` section enabled); targets : the target
    ``ObjectModel`` list the distractors may share (``clutter.source: same``); K : (3, 3) float64 intrinsics of
    the camera the occlusion estimate projects into. Loading a source of its own checks its meshes once; what
    that repaired is in :attr:`warnings`.
    """

    def __init__(self, config: dict, targets: list, K: np.ndarray):
        self.config = config
        self.settings = cl = config["clutter"]
        self.K = K
        self.targets = targets
        self.warnings: list[str] = []
        if cl["support_plane"] and config["camera"]["elevation_deg"][0] <= 0:
            raise ConfigError(f"field 'clutter.support_plane': the camera must look from above the plane, but "
                              f"'camera.elevation_deg' starts at {config['camera']['elevation_deg'][0]} (make it > 0)")
        if cl["source"] == "same":
            self.distractor_objects = targets
        else:
            found = load_object_source(cl["source"])
            if not found:
                raise ConfigError("field 'clutter.source': the source holds no objects")
            self.distractor_objects, warnings = check_models(found, cl["source"].get("repair", REPAIR_DEFAULT))
            self.warnings = [f"clutter.source: {w}" for w in warnings]
        if cl["distractors"][1] > 0 and not self.distractor_objects:
            raise ConfigError("field 'clutter.source': no usable distractor objects")
        self.plane_mesh = plane_mesh_path(default_cache_dir()) if cl["support_plane"] else None
        self._info: dict[Path, MeshInfo] = {}

    def info(self, kind: str, object_id: int) -> MeshInfo:
        """Bounding sphere and resting poses of a target (``kind`` "target") or distractor ("distractor") object."""
        model = (self.targets if kind == "target" else self.distractor_objects)[object_id]
        if model.mesh_path not in self._info:  # by mesh: "same" distractors share the targets' entries
            from xsection_toolkit.dataset_spec.meshes import read_mesh

            self._info[model.mesh_path] = mesh_info(read_mesh(model.mesh_path),
                                                    rest_poses=self.settings["support_plane"])
        return self._info[model.mesh_path]

    def place(self, p, render_attempt: int = 0) -> Placement:
        """The placement of sample plan ``p``'s distractors whose projected occlusion is nearest the drawn goal.

        Candidates are drawn in order (``clutter.placement_attempts`` at most); the first whose projected
        estimate lies within 0.05 of the goal and inside ``clutter.occlusion`` ends the search, otherwise the
        nearest in-range (then nearest overall) candidate is kept. Deterministic: a function of the config, the
        plan and ``render_attempt``.
        """
        cl = self.settings
        lo, hi = cl["occlusion"]
        target = self.info("target", p.object_id)
        sources = [self.info("distractor", i) for i in range(len(self.distractor_objects))]
        best, best_score = None, None
        for candidate in range(cl["placement_attempts"]):
            draw = plan_clutter(self.config, p.index, p.attempt, render_attempt, candidate)
            placement = place(draw, p.world_from_object, target, sources, p.world_from_camera, cl["support_plane"])
            placement.estimate = projected_occlusion(placement, target, sources, self.K, p.world_from_camera)
            # Too few distractors (spheres that met) or an estimate outside the range rank behind any that fit.
            score = (len(placement.distractors) < cl["distractors"][0], not lo <= placement.estimate <= hi,
                     abs(placement.estimate - draw.goal))
            if best_score is None or score < best_score:
                best, best_score = placement, score
            if score[:2] == (False, False) and score[2] <= 0.05:
                break
        return best
