"""Camera conventions (xsection_toolkit.dataset_spec.camera) against values computed by hand."""

from __future__ import annotations

import numpy as np
import pytest

from xsection_toolkit.dataset_spec.camera import (
    BLENDER_FROM_OPENCV,
    ROTATION_ATOL,
    CameraError,
    PinholeCamera,
    blender_camera_params,
    check_rigid,
    invert_rigid,
    look_at,
    pixel_rays,
    project,
    projected_box,
    scale_intrinsics,
    unproject,
)


def K_of(fx, fy, cx, cy) -> np.ndarray:
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


# ------------------------------------------------------------------------------------------- rigid transforms


def test_invert_rigid_matches_the_hand_inverse_and_round_trips():
    # 90 degrees about z, then a translation (1, 2, 3).
    T = np.array([[0.0, -1.0, 0.0, 1.0], [1.0, 0.0, 0.0, 2.0], [0.0, 0.0, 1.0, 3.0], [0.0, 0.0, 0.0, 1.0]])
    # R^T = [[0, 1, 0], [-1, 0, 0], [0, 0, 1]]; -R^T t = -(2, -1, 3).
    want = np.array([[0.0, 1.0, 0.0, -2.0], [-1.0, 0.0, 0.0, 1.0], [0.0, 0.0, 1.0, -3.0], [0.0, 0.0, 0.0, 1.0]])
    inv = invert_rigid(T, "T")
    np.testing.assert_array_equal(inv, want)
    np.testing.assert_allclose(T @ inv, np.eye(4), atol=1e-15)
    np.testing.assert_allclose(invert_rigid(inv), T, atol=1e-15)


def test_rigid_check_accepts_four_digit_rotations_and_rejects_scale_shear_and_reflection():
    c = 0.7071  # cos 45 degrees to four digits: R^T R is off by 2e-5, well inside the tolerance
    hand = np.eye(4)
    hand[:3, :3] = [[c, -c, 0.0], [c, c, 0.0], [0.0, 0.0, 1.0]]
    check_rigid(hand, "hand")
    scaled = np.diag([1.01, 1.01, 1.01, 1.0])  # R^T R - I = 0.0201 on the diagonal
    reflected = np.diag([1.0, 1.0, -1.0, 1.0])
    sheared = np.eye(4)
    sheared[0, 1] = 0.01
    for bad in (scaled, reflected, sheared):
        with pytest.raises(CameraError, match="world_from_camera: .*rigid"):
            invert_rigid(bad, "world_from_camera")
    assert 2e-5 < ROTATION_ATOL < 0.01


# ------------------------------------------------------------------------------------------- intrinsics


def test_scale_intrinsics_keeps_integer_pixel_centres():
    # The documented convention: pixel corners scale, so cx' = (cx + 0.5) * s - 0.5 and fx' = s * fx.
    K = K_of(500.0, 600.0, 319.5, 239.5)  # the principal point at the centre of a 640 x 480 image
    half = scale_intrinsics(K, 0.5)
    np.testing.assert_array_equal(half, K_of(250.0, 300.0, 159.5, 119.5))  # the centre of 320 x 240
    np.testing.assert_array_equal(scale_intrinsics(K_of(500.0, 600.0, 100.0, 0.0), 0.5),
                                  K_of(250.0, 300.0, 49.75, -0.25))
    per_axis = scale_intrinsics(K, (0.5, 0.25))
    np.testing.assert_array_equal(per_axis, K_of(250.0, 150.0, 159.5, 59.5))
    # A point on the left edge of pixel column 0 (u = -0.5) stays on the left edge of column 0.
    p = np.array([[(-0.5 - 319.5) / 500.0, 0.0, 1.0]])
    assert project(half, p)[0, 0] == pytest.approx(-0.5)
    cam = PinholeCamera(K, 640, 480).scaled(0.5)
    assert (cam.width, cam.height, cam.cx, cam.cy) == (320, 240, 159.5, 119.5)


# ------------------------------------------------------------------------------------------- projection


def test_project_and_unproject_a_known_point():
    K = K_of(500.0, 400.0, 320.0, 240.0)
    # u = 500 * 0.1 / 2 + 320 = 345, v = 400 * -0.2 / 2 + 240 = 200.
    np.testing.assert_allclose(project(K, [[0.1, -0.2, 2.0]]), [[345.0, 200.0]], atol=1e-12)
    np.testing.assert_allclose(unproject(K, [[345.0, 200.0]], [2.0]), [[0.1, -0.2, 2.0]], atol=1e-12)


def test_pixel_rays_pass_through_pixel_centres():
    K = K_of(4.0, 2.0, 2.0, 1.0)
    rays = pixel_rays(K, 5, 3)
    assert rays.shape == (3, 5, 3) and rays.dtype == np.float64
    np.testing.assert_array_equal(rays[1, 2], [0.0, 0.0, 1.0])  # the principal point is pixel (row 1, col 2)
    np.testing.assert_array_equal(rays[0, 0], [-0.5, -0.5, 1.0])  # ((0 - 2) / 4, (0 - 1) / 2, 1)
    np.testing.assert_array_equal(rays[2, 4], [0.5, 0.5, 1.0])
    np.testing.assert_allclose(project(K, rays.reshape(-1, 3)).reshape(3, 5, 2)[2, 4], [4.0, 2.0])


def test_projected_box_covers_the_projection_and_handles_points_behind_and_off_image():
    K = K_of(100.0, 100.0, 9.5, 9.5)  # a 20 x 20 image
    pts = np.array([[-0.05, 0.0, 1.0], [0.05, 0.02, 1.0]])
    # u in [4.5, 14.5] -> corners [5, 15] -> (5 - 1, 15 + 1); v in [9.5, 11.5] -> corners [10, 12] -> (9, 13).
    assert projected_box(K, pts, 20, 20, pad=1) == (4, 9, 16, 13)
    assert projected_box(K, pts, 20, 20, pad=0) == (5, 10, 15, 12)
    assert projected_box(K, pts, 10, 10, pad=1) == (4, 9, 10, 10)  # clipped to the frame
    assert projected_box(K, [[0.05, 0.0, 1.0], [0.0, 0.0, -1.0]], 20, 20) == (0, 0, 20, 20)  # one point behind
    assert projected_box(K, [[1.0, 0.0, 1.0], [1.1, 0.0, 1.0]], 20, 20) is None  # u >= 109.5: off the image
    assert projected_box(K, [[0.0, 0.0, 0.01]], 20, 20, near=0.05) == (0, 0, 20, 20)


# ------------------------------------------------------------------------------------------- poses


def test_look_at_axes_are_opencv():
    T = look_at([2.0, 0.0, 0.0], [0.0, 0.0, 0.0], up=[0.0, 0.0, 1.0])
    # z forward = towards the target (-x); x right = z cross up = +y; y down = z cross x = -z (world down).
    np.testing.assert_allclose(T[:3, 2], [-1.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(T[:3, 0], [0.0, 1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(T[:3, 1], [0.0, 0.0, -1.0], atol=1e-15)
    np.testing.assert_array_equal(T[:3, 3], [2.0, 0.0, 0.0])
    np.testing.assert_array_equal(T[3], [0.0, 0.0, 0.0, 1.0])
    # Looking straight down along up still gives a proper rotation.
    down = look_at([0.0, 0.0, 3.0], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(down[:3, 2], [0.0, 0.0, -1.0], atol=1e-15)
    check_rigid(down, "down")


def test_blender_conversion_flips_y_and_z_and_places_the_principal_point():
    T = look_at([2.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    blender = T @ BLENDER_FROM_OPENCV
    # Blender's camera looks down its local -Z with +Y up.
    np.testing.assert_allclose(-blender[:3, 2], [-1.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(blender[:3, 1], [0.0, 0.0, 1.0], atol=1e-15)
    np.testing.assert_array_equal(blender[:3, 3], T[:3, 3])

    centred = blender_camera_params(K_of(500.0, 500.0, 319.5, 239.5), 640, 480)
    assert centred["lens"] == pytest.approx(500.0 * 36.0 / 640)  # 28.125 mm on a 36 mm sensor
    assert centred["shift_x"] == 0.0 and centred["shift_y"] == 0.0
    assert (centred["pixel_aspect_x"], centred["pixel_aspect_y"]) == (1.0, 1.0)
    # Principal point 10 px right of and 10 px below the centre: the view plane shifts left and up by 10 / 640.
    off = blender_camera_params(K_of(500.0, 500.0, 329.5, 249.5), 640, 480)
    assert off["shift_x"] == pytest.approx(-10 / 640) and off["shift_y"] == pytest.approx(10 / 640)
    # fy = 2 fx: Blender takes fy from fx through the pixel aspect; the y shift is in units of the width, halved.
    tall = blender_camera_params(K_of(500.0, 1000.0, 319.5, 249.5), 640, 480)
    assert (tall["pixel_aspect_x"], tall["pixel_aspect_y"]) == (2.0, 1.0)
    assert tall["shift_y"] == pytest.approx(0.5 * 10 / 640)
