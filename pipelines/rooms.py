"""Procedural rooms: the embedded-default RGB-D background source, ray-cast analytically.

A frame is a room (floor, walls, ceiling) with a table, furniture and clutter, all axis-aligned boxes, intersected
exactly with NumPy slab tests (no meshes), textured procedurally and Lambert-shaded, with optional structured-light
depth holes. Cameras follow :mod:`xsection_toolkit.dataset_spec.camera`; frames are
:class:`~xsection_toolkit.pipelines.backgrounds.Background` objects like every other background source's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from xsection_toolkit.dataset_spec.camera import (
    NYU_K,
    invert_rigid,
    look_at,
    pixel_rays,
    projected_box,
    scale_intrinsics,
    transform_points,
)
from xsection_toolkit.dataset_spec.intersections import ray_box_interval
from xsection_toolkit.pipelines.backgrounds import (
    NYU_HEIGHT,
    NYU_WIDTH,
    Background,
    BackgroundError,
    checked_K,
    frame_index,
)

# Room faces are surfaces 0-5: 2 * axis + (0 for the low side, 1 for the high side); boxes follow from 6.
FLOOR, CEILING = 4, 5
FIRST_BOX = 6
# Per-pixel random numbers (sensor noise, hole dropout) come in blocks of whole rows, one generator per block.
NOISE_ROW_BLOCK = 16
SENSOR_NOISE_STREAM, DROPOUT_STREAM = 4, 5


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
    return scale_intrinsics(NYU_K, (width / NYU_WIDTH, height / NYU_HEIGHT))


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
        self.K = checked_K(_nyu_like_K(width, height) if K is None else K, width, height, "backgrounds.K")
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
        i = frame_index(i, self.count, self.name)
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
        the :class:`RoomScene` as ``scene``. (:meth:`get` makes a window of it alone.)"""
        scene = self.scene(i)
        window = self._window(None)
        ray = self._cast(scene, window)
        rgb = self._shade(scene, i, ray, window)
        H, W = self.height, self.width
        return {"rgb": rgb.reshape(H, W, 3), "depth_m": ray["depth"].reshape(H, W).astype(np.float32),
                "surface": ray["surface"].reshape(H, W), "scene": scene}

    def _window(self, window) -> tuple[int, int, int, int]:
        if window is None:
            return 0, 0, self.width, self.height
        x0, y0, x1, y1 = (int(v) for v in window)
        if not (0 <= x0 < x1 <= self.width and 0 <= y0 < y1 <= self.height):
            raise BackgroundError(f"{self.name}: window {[x0, y0, x1, y1]} is not inside the "
                                  f"{self.width}x{self.height} frame")
        return x0, y0, x1, y1

    def _cast(self, scene: RoomScene, window: tuple[int, int, int, int]) -> dict:
        """Nearest hits of the window's pixel rays (row-major, N = its pixel count): ``depth`` (N,) float32 planar m,
        ``surface`` (N,) int32, ``axis`` (N,) int32 of the face normal, ``d`` (3, N) float32 world directions."""
        x0, y0, x1, y1 = window
        R = scene.world_from_camera[:3, :3].astype(np.float32)
        eye = scene.world_from_camera[:3, 3].astype(np.float32)
        rays = self._rays_t.reshape(3, self.height, self.width)[:, y0:y1, x0:x1].reshape(3, -1)
        # Structure of arrays, float32: per-axis (N,) rows vectorise well, and the depth error stays below
        # a micrometre at 5 m. d has unit camera-z, so the ray length t is the planar depth. Written out rather
        # than R @ rays: a matrix product may round a column differently with the batch it is in.
        d = np.stack([R[k, 0] * rays[0] + R[k, 1] * rays[1] + R[k, 2] * rays[2] for k in range(3)])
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
        h, w = window[3] - window[1], window[2] - window[0]
        # Each box is tested on the pixels of its projected rectangle, as 2-D views: no gathers, and the writes
        # below land in depth, axis and surface themselves.
        depth_2d, axis_2d, surface_2d, inv_2d = depth.reshape(h, w), axis.reshape(h, w), surface.reshape(h, w), \
            inv.reshape(3, h, w)
        camera_from_world = invert_rigid(scene.world_from_camera, "RoomScene.world_from_camera")
        for b, (lo, hi) in enumerate(scene.boxes.astype(np.float32)):
            rect = self._candidates(camera_from_world, lo, hi, window)
            if rect is None:
                continue
            # 0 * inf on a slab plane gives NaN, which never hits (nan="miss").
            t_near, t_far, ax = ray_box_interval(eye, lo, hi, inv_direction=inv_2d[(slice(None), *rect)])
            box_depth = depth_2d[rect]
            hit = (t_near <= t_far) & (t_near > 1e-6) & (t_near < box_depth)
            box_depth[hit] = t_near[hit]
            axis_2d[rect][hit] = ax[hit]
            surface_2d[rect][hit] = FIRST_BOX + b
        return {"depth": depth, "surface": surface, "axis": axis, "d": d}

    def _candidates(self, camera_from_world: np.ndarray, lo: np.ndarray, hi: np.ndarray, window
                    ) -> tuple[slice, slice] | None:
        """(rows, columns) of ``window``'s pixels inside the box's projected bounding rectangle (all pixels if it
        straddles the camera); None if none."""
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        cam = transform_points(camera_from_world, corners)
        if np.all(cam[:, 2] <= 0):
            return None
        # A corner this close to the camera plane projects far outside the frame: test every pixel.
        box = projected_box(self.K, cam, self.width, self.height, pad=1, near=1e-3)
        if box is None:
            return None
        wx0, wy0, wx1, wy1 = window
        x0, y0, x1, y1 = max(box[0], wx0), max(box[1], wy0), min(box[2], wx1), min(box[3], wy1)
        if x0 >= x1 or y0 >= y1:
            return None
        return slice(y0 - wy0, y1 - wy0), slice(x0 - wx0, x1 - wx0)

    # ---- appearance

    def _shade(self, scene: RoomScene, i: int, ray: dict, window) -> np.ndarray:
        """(N, 3) uint8 RGB of the ray-cast ``ray`` (:meth:`_cast`) of ``window``: procedural albedo x (ambient +
        Lambert) + sensor noise."""
        rng = self._rng(i, 1)
        surface, axis, d = ray["surface"], ray["axis"], ray["d"]
        d_axis = np.where(axis == 0, d[0], np.where(axis == 1, d[1], d[2]))
        eye = scene.world_from_camera[:3, 3].astype(np.float32)
        points = eye[:, None] + d * ray["depth"][None]  # (3, N)
        facing = np.where(d_axis > 0, np.float32(-1), np.float32(1))  # normal = facing * e_axis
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
        noise = self._row_blocks(i, SENSOR_NOISE_STREAM, window, "normal").reshape(-1)
        rgb += (noise * np.float32(2.0) + np.float32(0.5))[:, None]
        return np.clip(rgb, 0, 255).astype(np.uint8)

    # ---- holes

    def hole_mask(self, i: int, depth: np.ndarray, window: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """(h, w) bool, True where a structured-light sensor would report no depth for ``depth`` (h, w), the
        ``window`` (x0, y0, x1, y1) px of frame ``i`` (default the whole frame).

        A pixel's hole depends on the depth to its right (the projector's shadow) and within 2 px (edges): it is
        the whole frame's where the window reaches the frame's right edge and 2 px past the pixel elsewhere
        (:meth:`get` makes its depth so).
        """
        rng = self._rng(i, 3)
        window = self._window(window)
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
        mask |= jump & (self._row_blocks(i, DROPOUT_STREAM, window, "uniform") < 0.6)
        # A few blobs (dark, shiny or grazing surfaces), drawn on the whole frame (well under a millisecond).
        blobs = np.zeros((self.height, self.width), np.uint8)
        scale = max(self.height, self.width) / 640.0
        for _ in range(rng.integers(1, 5)):
            centre = (int(rng.integers(0, self.width)), int(rng.integers(0, self.height)))
            axes = (max(1, int(rng.uniform(4, 30) * scale)), max(1, int(rng.uniform(3, 20) * scale)))
            cv2.ellipse(blobs, centre, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
        x0, y0, x1, y1 = window
        return mask | blobs[y0:y1, x0:x1].astype(bool)

    def _row_blocks(self, i: int, stream: int, window, kind: str) -> np.ndarray:
        """(h, w) float32 standard normal (``kind`` "normal") or uniform [0, 1) numbers of ``window``'s pixels.

        Drawn in blocks of :data:`NOISE_ROW_BLOCK` whole rows, each block from a generator of its own, so a
        window draws only the blocks it meets and each pixel gets the same number as in the whole frame.
        """
        x0, y0, x1, y1 = window
        first, last = y0 // NOISE_ROW_BLOCK, (y1 - 1) // NOISE_ROW_BLOCK
        blocks = []
        for b in range(first, last + 1):
            g = np.random.default_rng([self.seed, i, stream, b])
            shape = (NOISE_ROW_BLOCK, self.width)
            blocks.append(g.standard_normal(shape, dtype=np.float32) if kind == "normal"
                          else g.random(shape, dtype=np.float32))
        rows = np.concatenate(blocks)
        return rows[y0 - first * NOISE_ROW_BLOCK:y1 - first * NOISE_ROW_BLOCK, x0:x1]

    #: Windows are supported: ``get(i, window)`` makes only a window's pixels, each the whole frame's exactly.
    supports_window = True

    def get(self, i: int, window: tuple[int, int, int, int] | None = None) -> Background:
        """Frame ``i``, with holes in its depth when the source was made with ``holes``.

        ``window`` (x0, y0, x1, y1) px: only those pixels are made (what a crop needs costs a fraction of a
        frame); the (H, W) arrays are 0 outside it, and every pixel inside is the whole frame's exactly.
        """
        x0, y0, x1, y1 = window = self._window(window)
        rgb = np.zeros((self.height, self.width, 3), np.uint8)
        depth = np.zeros((self.height, self.width), np.float32)
        scene = self.scene(i)
        # Holes look 2 px around a pixel and along its row to the frame's right edge: cast that, shade the window.
        cast = (max(0, x0 - 2), max(0, y0 - 2), self.width, min(self.height, y1 + 2)) if self.holes else window
        ray = self._cast(scene, cast)
        ch, cw = cast[3] - cast[1], cast[2] - cast[0]
        inner = (slice(y0 - cast[1], y1 - cast[1]), slice(x0 - cast[0], x1 - cast[0]))

        def in_window(a: np.ndarray) -> np.ndarray:  # (..., cast pixels) -> (..., window pixels)
            return a.reshape(*a.shape[:-1], ch, cw)[(..., *inner)].reshape(*a.shape[:-1], -1)

        shaded = self._shade(scene, i, {k: in_window(v) for k, v in ray.items()}, window)
        rgb[y0:y1, x0:x1] = shaded.reshape(y1 - y0, x1 - x0, 3)
        cast_depth = ray["depth"].reshape(ch, cw)
        win_depth = cast_depth[inner]
        if self.holes:
            win_depth = np.where(self.hole_mask(i, cast_depth, cast)[inner], np.float32(0), win_depth)
        depth[y0:y1, x0:x1] = win_depth
        return Background(rgb, depth, self.K.copy(), f"procedural/{self.seed}/{i:06d}")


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
