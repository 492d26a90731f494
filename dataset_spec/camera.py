"""Camera conventions, in one place.

Everything in this project uses the OpenCV pinhole convention:

- camera frame: x right, y down, z forward (the optical axis);
- ``K``: (3, 3) float64, ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels;
- **pixel centres sit at integer coordinates**: pixel ``(row v, col u)`` covers
  ``[u - 0.5, u + 0.5) x [v - 0.5, v + 0.5)`` and its centre projects to ``(u, v)``, so a point at
  ``(x, y, z)`` lands at ``u = fx * x / z + cx``, ``v = fy * y / z + cy``;
- poses are (4, 4) float64 rigid transforms ``world_from_camera`` / ``world_from_object``
  (a point in the camera frame maps to the world by ``world_from_camera @ p``);
- depth is planar z along the optical axis in metres.

Blender's camera looks down its local -Z with +Y up; ``BLENDER_FROM_OPENCV`` is the only conversion.

This module is the one home of the camera geometry: rigid transforms (:func:`check_rigid`,
:func:`invert_rigid`), intrinsics scaling, projection, pixel rays and the projected box of points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Camera-frame flip between OpenCV (x right, y down, z forward) and Blender (x right, y up, z backward).
BLENDER_FROM_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])

YCBV_K_0000_0059 = ((1066.778, 0.0, 312.9869), (0.0, 1067.487, 241.3109), (0.0, 0.0, 1.0))
YCBV_K_0060_ON = ((1077.836, 0.0, 323.7872), (0.0, 1078.189, 279.6921), (0.0, 0.0, 1.0))
NYU_K = ((518.8579, 0.0, 325.5824), (0.0, 519.4696, 253.7362), (0.0, 0.0, 1.0))

#: Largest element of ``|R^T R - I|`` for which a rotation block counts as a rotation. Loose enough for matrices
#: written by hand with four significant digits, tight enough to reject any scale or shear worth the name
#: (a 0.1 % scale already gives 2e-3).
ROTATION_ATOL = 1e-3


class CameraError(ValueError):
    """Degenerate or inconsistent camera parameters."""


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics ``K`` (3, 3) float64 and an image size in pixels."""

    K: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        object.__setattr__(self, "K", K)
        check_intrinsics(K, self.width, self.height)

    @property
    def fx(self) -> float:
        """Horizontal focal length in pixels."""
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        """Vertical focal length in pixels."""
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        """Principal point column in pixels (integer pixel-centre convention)."""
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        """Principal point row in pixels (integer pixel-centre convention)."""
        return float(self.K[1, 2])

    def scaled(self, factor: float) -> "PinholeCamera":
        """The same camera at ``factor`` times the resolution (pixel centres stay consistent)."""
        return PinholeCamera(scale_intrinsics(self.K, factor), round(self.width * factor), round(self.height * factor))

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points -> (N, 2) pixel coordinates ``(u, v)``."""
        return project(self.K, points_cam)

    def pixel_rays(self) -> np.ndarray:
        """(H, W, 3) float64 ray directions in the camera frame with z = 1, one per pixel centre."""
        return pixel_rays(self.K, self.width, self.height)


def check_intrinsics(K: np.ndarray, width: int, height: int, where: str = "camera") -> None:
    """Raise :class:`CameraError` naming ``where`` if ``K``/size cannot describe a pinhole camera."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise CameraError(f"{where}.K: expected a 3x3 matrix, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise CameraError(f"{where}.K: contains NaN or infinity")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise CameraError(f"{where}.K: focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    if abs(K[0, 1]) > 1e-9 or abs(K[1, 0]) > 1e-9 or np.any(np.abs(K[2] - [0, 0, 1]) > 1e-9):
        raise CameraError(f"{where}.K: expected [[fx,0,cx],[0,fy,cy],[0,0,1]] (no skew), got {K.tolist()}")
    if int(width) != width or int(height) != height or width < 1 or height < 1:
        raise CameraError(f"{where}.width/height: must be positive integers, got {width}x{height}")
    # Pixel centres sit at integers, so the image spans [-0.5, W - 0.5] x [-0.5, H - 0.5].
    if not (-0.5 <= K[0, 2] <= width - 0.5 and -0.5 <= K[1, 2] <= height - 0.5):
        raise CameraError(f"{where}.K: principal point (cx, cy) = ({K[0, 2]}, {K[1, 2]}) lies outside the "
                          f"{width}x{height} image")


def check_pose(T: np.ndarray, where: str) -> np.ndarray:
    """Return ``T`` as (4, 4) float64 after checking it is a finite rigid transform (scale allowed for objects)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise CameraError(f"{where}: expected a 4x4 matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise CameraError(f"{where}: contains NaN or infinity")
    if np.any(np.abs(T[3] - [0, 0, 0, 1]) > 1e-9):
        raise CameraError(f"{where}: last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    if abs(np.linalg.det(T[:3, :3])) < 1e-12:
        raise CameraError(f"{where}: rotation block is singular (not invertible)")
    return T


def check_rigid(T: np.ndarray, where: str) -> np.ndarray:
    """Return ``T`` as (4, 4) float64 after checking it is a rigid transform (rotation and translation only).

    On top of :func:`check_pose`, the rotation block ``R`` must satisfy ``|R^T R - I| <= ROTATION_ATOL``
    element-wise and ``det R > 0``; raises :class:`CameraError` naming ``where`` otherwise.
    """
    T = check_pose(T, where)
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > ROTATION_ATOL or np.linalg.det(R) < 0:
        raise CameraError(f"{where}: rotation block is not a proper rotation (R^T R != I within {ROTATION_ATOL} "
                          "or det < 0); a rigid transform is required")
    return T


def invert_rigid(T: np.ndarray, where: str = "transform") -> np.ndarray:
    """(4, 4) float64 inverse ``[R^T | -R^T t]`` of a rigid transform ``T`` (checked by :func:`check_rigid`).

    Exact for an orthonormal ``R``; for a block within :data:`ROTATION_ATOL` of a rotation it is accurate to
    about that tolerance.
    """
    T = check_rigid(T, where)
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def scale_intrinsics(K: np.ndarray, factor: float | tuple[float, float]) -> np.ndarray:
    """(3, 3) float64 intrinsics for an image resized by ``factor`` (one number, or ``(sx, sy)`` per axis).

    Pixel centres sit at integer coordinates, so it is the pixel *corners* (``u + 0.5``) that scale:
    ``fx' = sx fx`` and ``cx' = (cx + 0.5) sx - 0.5`` (likewise ``fy``, ``cy`` with ``sy``). Halving a 640-wide
    image whose ``cx = 319.5`` (its centre) gives ``cx' = 159.5``, the centre of the 320-wide image.
    """
    sx, sy = (factor, factor) if np.isscalar(factor) else factor
    K = np.array(K, dtype=np.float64)
    K[0, 0] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K


def project(K: np.ndarray, points_cam: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points (z > 0) -> (N, 2) float64 pixel coordinates ``(u, v)``."""
    p = np.asarray(points_cam, dtype=np.float64)
    z = p[:, 2]
    return np.stack([K[0, 0] * p[:, 0] / z + K[0, 2], K[1, 1] * p[:, 1] / z + K[1, 2]], axis=1)


def unproject(K: np.ndarray, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(N, 2) pixel coordinates ``(u, v)`` at planar depths ``z`` (N,) metres -> (N, 3) float64 camera-frame points."""
    uv = np.asarray(uv, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    return np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], axis=1)


def pixel_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W, 3) float64 camera-frame directions through pixel centres, normalised to z = 1."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)


def projected_box(K: np.ndarray, points_cam: np.ndarray, width: int, height: int, pad: int = 1,
                  near: float = 1e-6) -> tuple[int, int, int, int] | None:
    """Integer pixel region ``(x0, y0, x1, y1)`` that holds the projection of ``points_cam``.

    ``points_cam``: (N, 3) camera-frame points in metres (e.g. a mesh's vertices or a box's corners). The region
    is in pixel-corner coordinates with ``x1``/``y1`` exclusive (pixel columns ``x0 .. x1 - 1``): the bounding
    box ``[min u + 0.5, max u + 0.5] x [min v + 0.5, max v + 0.5]`` of the projected points, grown by ``pad``
    pixels, rounded outwards and clipped to the ``width`` x ``height`` frame. Every pixel whose centre ray meets
    the convex hull of the points lies inside. A point at ``z <= near`` makes the projection unbounded: the whole
    frame is returned. None if the region misses the frame.
    """
    p = np.asarray(points_cam, dtype=np.float64)
    if np.any(p[:, 2] <= near):
        return 0, 0, int(width), int(height)
    corner = project(K, p) + 0.5
    x0, y0 = np.floor(corner.min(axis=0)).astype(int) - pad
    x1, y1 = np.ceil(corner.max(axis=0)).astype(int) + pad
    x0, y0, x1, y1 = max(int(x0), 0), max(int(y0), 0), min(int(x1), int(width)), min(int(y1), int(height))
    return (x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None


def backproject(depth_m: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) planar depth in metres -> (H, W, 3) camera-frame points (0 depth gives the origin)."""
    h, w = depth_m.shape
    return pixel_rays(K, w, h) * depth_m[..., None]


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to (N, 3) points."""
    p = np.asarray(points, dtype=np.float64)
    return p @ T[:3, :3].T + T[:3, 3]


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) ``world_from_camera`` (OpenCV axes) for a camera at ``eye`` looking at ``target``."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    if abs(np.dot(z, up / np.linalg.norm(up))) > 0.999:
        up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, eye
    return T


def blender_camera_params(K: np.ndarray, width: int, height: int, sensor_width_mm: float = 36.0) -> dict:
    """Blender camera settings that reproduce ``K`` exactly at ``width`` x ``height``.

    Blender derives the vertical focal length from the horizontal one through the pixel aspect
    (``fy = fx * aspect_x / aspect_y`` with horizontal sensor fit) and places the principal point with
    ``shift_x``/``shift_y`` in units of the image width. Both aspects must be >= 1.
    """
    check_intrinsics(K, width, height)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    ratio = fy / fx
    aspect_x, aspect_y = (ratio, 1.0) if ratio >= 1.0 else (1.0, 1.0 / ratio)
    ycor = aspect_y / aspect_x
    return {
        "sensor_fit": "HORIZONTAL",
        "sensor_width": sensor_width_mm,
        "lens": fx * sensor_width_mm / width,
        # Principal point in pixel-corner coordinates is (cx + 0.5, cy + 0.5); Blender shifts the view
        # plane, so the optical axis moves the opposite way (x) and with the image's flipped y.
        "shift_x": (width / 2.0 - (cx + 0.5)) / width,
        "shift_y": ycor * ((cy + 0.5) - height / 2.0) / width,
        "pixel_aspect_x": aspect_x,
        "pixel_aspect_y": aspect_y,
    }
