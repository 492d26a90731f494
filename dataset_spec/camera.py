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

Blender's camera looks down its local -Z with +Y up; ``blender_from_opencv`` is the only conversion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Camera-frame flip between OpenCV (x right, y down, z forward) and Blender (x right, y up, z backward).
BLENDER_FROM_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])

YCBV_K_0000_0059 = ((1066.778, 0.0, 312.9869), (0.0, 1067.487, 241.3109), (0.0, 0.0, 1.0))
YCBV_K_0060_ON = ((1077.836, 0.0, 323.7872), (0.0, 1078.189, 279.6921), (0.0, 0.0, 1.0))
NYU_K = ((518.8579, 0.0, 325.5824), (0.0, 519.4696, 253.7362), (0.0, 0.0, 1.0))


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
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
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


def scale_intrinsics(K: np.ndarray, factor: float) -> np.ndarray:
    """Intrinsics for an image resized by ``factor`` with integer pixel centres kept consistent."""
    K = np.array(K, dtype=np.float64)
    K[0, 0] *= factor
    K[1, 1] *= factor
    K[0, 2] = (K[0, 2] + 0.5) * factor - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * factor - 0.5
    return K


def project(K: np.ndarray, points_cam: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points (z > 0) -> (N, 2) float64 pixel coordinates ``(u, v)``."""
    p = np.asarray(points_cam, dtype=np.float64)
    z = p[:, 2]
    return np.stack([K[0, 0] * p[:, 0] / z + K[0, 2], K[1, 1] * p[:, 1] / z + K[1, 2]], axis=1)


def pixel_rays(K: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W, 3) float64 camera-frame directions through pixel centres, normalised to z = 1."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)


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
