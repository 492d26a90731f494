"""The crop rule of ``dataset_spec/crop.py`` on frames small enough to compute every value by hand.

The frames are 2 x 4 px and the box ``(0, 0, 4, 2)`` resizes them to a 2 x 1 crop: crop pixel ``a`` samples the
frame at ``u = 2a + 0.5``, ``v = 0.5``, i.e. the four frame pixels of columns ``2a, 2a + 1`` with weight 1/4
each (exact in cv2's 1/32 px interpolation grid).
"""

from __future__ import annotations

import numpy as np
import pytest

from xsection_toolkit.dataset_spec import crop

BOX = (0.0, 0.0, 4.0, 2.0)
SIZE = (2, 1)


def frame(*rows) -> np.ndarray:
    return np.array(rows, dtype=np.float32)


def test_thickness_keeps_the_objects_value_at_the_edge():
    # Object in columns 0-2; column 2 is half of crop pixel 1's taps (coverage 0.5, so mask 1).
    sil = np.array([[1, 1, 1, 0], [1, 1, 1, 0]], bool)
    t = frame([0.02, 0.04, 0.06, 0.0], [0.02, 0.04, 0.06, 0.0])
    out = crop.crop_thickness(t, sil, BOX, SIZE)
    # Bilinear would give [0.03, 0.03]: the edge pulled half way to 0.
    np.testing.assert_allclose(out, [[0.03, 0.06]], rtol=1e-6)
    assert out.dtype == np.float32


def test_thickness_is_exactly_zero_where_the_mask_is_zero():
    sil = np.array([[1, 1, 1, 0], [1, 1, 0, 0]], bool)  # crop pixel 1: one object tap of four, coverage 0.25
    t = frame([0.02, 0.04, 0.06, 0.0], [0.02, 0.04, 0.0, 0.0])
    np.testing.assert_array_equal(crop.crop_mask_of(sil, BOX, SIZE), [[1, 0]])
    out = crop.crop_thickness(t, sil, BOX, SIZE)
    assert out[0, 1] == 0.0  # bilinear: 0.015 of thickness on a background pixel
    np.testing.assert_allclose(out[0, 0], 0.03, rtol=1e-6)


def test_depth_never_mixes_object_and_background():
    # Object (0.8 m) in columns 0-2, background wall (3.0 m) in column 3.
    sil = np.array([[1, 1, 1, 0], [1, 1, 1, 0]], bool)
    d = frame([0.8, 0.8, 0.8, 3.0], [0.8, 0.8, 0.8, 3.0])
    out = crop.crop_depth(d, sil, BOX, SIZE)
    np.testing.assert_allclose(out, [[0.8, 0.8]], rtol=1e-6)  # bilinear: [0.8, 1.9], a depth neither has
    # A background crop pixel next to the object takes the background's depth only.
    sil = np.array([[0, 0, 1, 0], [0, 0, 0, 0]], bool)
    d = frame([3.0, 3.0, 0.8, 3.2], [3.0, 3.0, 3.0, 3.2])
    out = crop.crop_depth(d, sil, BOX, SIZE)
    np.testing.assert_allclose(out, [[3.0, (3.2 + 3.0 + 3.2) / 3]], rtol=1e-6)  # bilinear: 2.55


def test_depth_holes_stay_holes_within_each_region():
    sil = np.array([[1, 1, 0, 0], [1, 1, 0, 0]], bool)
    # Object: one hole of four taps (kept, mean of the other three); background: three holes of four (0).
    d = frame([0.0, 1.0, 0.0, 0.0], [1.2, 1.1, 0.0, 2.5])
    out = crop.crop_depth(d, sil, BOX, SIZE)
    np.testing.assert_allclose(out, [[(1.0 + 1.2 + 1.1) / 3, 0.0]], rtol=1e-6)


def test_crop_object_applies_the_rule_to_every_channel():
    sil = np.array([[1, 1, 1, 0], [1, 1, 1, 0]], bool)
    d = frame([0.8, 0.8, 0.8, 3.0], [0.8, 0.8, 0.8, 3.0])
    t = frame([0.02, 0.04, 0.06, 0.0], [0.02, 0.04, 0.06, 0.0])
    rgb = np.zeros((2, 4, 3), np.uint8)
    rgb[:, 3] = 200
    c = crop.crop_object(BOX, SIZE, sil, rgb=rgb, depth=d, thickness=t)
    assert c["mask"].dtype == np.uint8 and c["rgb"].dtype == np.uint8
    np.testing.assert_array_equal(c["mask"], [[1, 1]])
    np.testing.assert_array_equal(c["rgb"][0, :, 0], [0, 100])  # colour stays bilinear (anti-aliased edges)
    np.testing.assert_allclose(c["depth"], [[0.8, 0.8]], rtol=1e-6)
    np.testing.assert_allclose(c["thickness"], [[0.03, 0.06]], rtol=1e-6)
    assert set(c) == {"mask", "rgb", "depth", "thickness"}


def _stack(*pixel_rows) -> np.ndarray:
    """(2, 4, L, 2) layers from rows of per-pixel interval lists (both rows alike)."""
    L = max(len(p) for p in pixel_rows[0])
    row = np.zeros((4, L, 2), np.float32)
    for u, intervals in enumerate(pixel_rows[0]):
        for k, iv in enumerate(intervals):
            row[u, k] = iv
    return np.stack([row, row])


def test_layers_are_resampled_per_layer_over_the_pixels_that_have_them():
    # Object in columns 0-2 with two intervals in columns 0-1 and one in column 2; a distractor at 3.
    sil = np.array([[1, 1, 1, 0], [1, 1, 1, 0]], bool)
    layers = _stack([[(0.8, 0.9), (1.0, 1.1)], [(0.8, 0.9), (1.0, 1.1)], [(0.8, 0.92)], [(2.0, 2.5)]])
    out = crop.crop_layers(layers, sil, BOX, SIZE)
    assert out.shape == (2, 2, 1, 2) and out.dtype == np.float32
    # Crop pixel 1 (columns 2-3, mask 1): layer 0 from column 2 only (bilinear would mix in the distractor's
    # 2.0 m); layer 1 is missing on half of the object's taps there (column 2 of {2}) so it stays 0, not 0.55.
    np.testing.assert_allclose(out[0, :, 0, 1], [0.8, 0.92], rtol=1e-6)
    np.testing.assert_array_equal(out[1, :, 0, 1], [0.0, 0.0])
    np.testing.assert_allclose(out[:, :, 0, 0], [[0.8, 0.9], [1.0, 1.1]], rtol=1e-6)


def test_layers_never_cross_after_resampling():
    # Two object pixels of different shape: one with intervals [1.0, 1.1], [1.2, 1.3], one with [1.25, 1.4].
    # Per-layer means would give layer 0 = [1.125, 1.25] overlapping layer 1 = [1.2, 1.3]: the nearest stack wins.
    sil = np.ones((2, 4), bool)
    layers = _stack([[(1.0, 1.1), (1.2, 1.3)], [(1.25, 1.4)], [(1.0, 1.1), (1.2, 1.3)], [(1.0, 1.1), (1.2, 1.3)]])
    layers[1, 1] = layers[0, 1]  # both rows: column 1 has the single long interval
    out = crop.crop_layers(layers, sil, BOX, SIZE)
    ends = out[:, :, 0, 0].reshape(-1)
    assert np.all(np.diff(ends[ends > 0]) >= 0), out[:, :, 0, 0]
    np.testing.assert_allclose(out[:, :, 0, 1], [[1.0, 1.1], [1.2, 1.3]], rtol=1e-6)


def test_crop_object_gives_the_amodal_mask_by_the_mask_rule():
    sil = np.array([[1, 1, 0, 0], [1, 1, 0, 0]], bool)
    amodal = np.array([[1, 1, 1, 0], [1, 1, 1, 0]], bool)  # the object goes on behind an occluder at 2-3
    c = crop.crop_object(BOX, SIZE, sil, amodal=amodal)
    np.testing.assert_array_equal(c["mask"], [[1, 0]])
    np.testing.assert_array_equal(c["amodal_mask"], [[1, 1]])
    assert c["amodal_mask"].dtype == np.uint8 and set(c) == {"mask", "amodal_mask"}


def test_paste_back_takes_object_values_from_object_pixels():
    # Crop pixel 0 is the object (0.05 m), crop pixel 1 background (a 9 m prediction). Frame column u maps to
    # crop a = (u + 0.5) / 2 - 0.5: -0.25, 0.25, 0.75, 1.25.
    c = np.array([[0.05, 9.0]], np.float32)
    plain, (rs, cs) = crop.paste_back(c, BOX, (2, 4))
    assert (rs, cs) == (slice(0, 2), slice(0, 4))
    np.testing.assert_allclose(plain[0], [0.05, 0.05 * 0.75 + 9 * 0.25, 0.05 * 0.25 + 9 * 0.75, 9.0], rtol=1e-6)
    masked, _ = crop.paste_back(c, BOX, (2, 4), crop_mask=np.array([[1, 0]], np.uint8))
    np.testing.assert_allclose(masked[0], [0.05, 0.05, 0.05, 9.0], rtol=1e-6)  # u = 3: no object tap, nearest


def test_paste_back_marks_frame_pixels_outside_the_box():
    c = np.ones((1, 2), np.float32)
    values, (rs, cs) = crop.paste_back(c, (1.0, 0.0, 3.0, 1.0), (2, 4))
    assert (rs, cs) == (slice(0, 1), slice(1, 3))
    np.testing.assert_array_equal(values, [[1.0, 1.0]])
    values, (rs, cs) = crop.paste_back(c, (1.5, 0.0, 3.5, 1.0), (2, 4))
    assert (rs, cs) == (slice(0, 1), slice(1, 4))
    np.testing.assert_array_equal(np.isnan(values), [[False, False, True]])  # centre 3.5 is on the right edge: out
    assert values.dtype == np.float32


def test_paste_back_identity_at_scale_one():
    rng = np.random.default_rng(0)
    c = rng.random((96, 128)).astype(np.float32)
    box = (37.0, 20.0, 37.0 + 128, 20.0 + 96)
    values, (rs, cs) = crop.paste_back(c, box, (240, 320))
    assert (rs, cs) == (slice(20, 116), slice(37, 165))
    np.testing.assert_array_equal(values, c)
    # ... and through the crop function itself: crop a frame and paste it back to exactly its pixels.
    frame = rng.random((240, 320)).astype(np.float32)
    back, (rs, cs) = crop.paste_back(crop.crop_and_resize(frame, box, (128, 96), "linear"), box, frame.shape)
    np.testing.assert_allclose(back, frame[rs, cs], atol=1e-6)


def test_paste_back_inverts_a_scaled_crop():
    H, W = 480, 640
    u, v = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    frame = 0.001 * u - 0.0007 * v + 0.5                 # linear: bilinear resampling reproduces it exactly
    box = (101.3, 57.8, 101.3 + 213.0, 57.8 + 159.75)    # 4:3, fractional, 1.66x downscale
    values, (rs, cs) = crop.paste_back(crop.crop_and_resize(frame, box, (128, 96), "linear"), box, (H, W))
    uu, vv = u[rs, cs] + 0.5, v[rs, cs] + 0.5
    inside = (uu >= box[0]) & (uu < box[2]) & (vv >= box[1]) & (vv < box[3])
    np.testing.assert_array_equal(np.isfinite(values), inside)     # exactly the box's pixels, NaN elsewhere
    interior = inside & (uu > box[0] + 2) & (uu < box[2] - 2) & (vv > box[1] + 2) & (vv < box[3] - 2)
    # cv2 interpolates on a 1/32-pixel grid: errors up to slope x 1/32 px per resampling, twice.
    np.testing.assert_allclose(values[interior], frame[rs, cs][interior], atol=1e-4)


def test_frame_to_crop_matrix_inverts_crop_to_frame_matrix():
    box = (101.3, 57.8, 314.3, 217.55)
    A = np.vstack([crop.crop_to_frame_matrix(box, (128, 96)), [0, 0, 1]])
    B = np.vstack([crop.frame_to_crop_matrix(box, (128, 96)), [0, 0, 1]])
    np.testing.assert_allclose(A @ B, np.eye(3), atol=1e-12)


def test_empty_mask_has_no_crop_box():
    with pytest.raises(ValueError, match="empty mask"):
        crop.crop_box_4x3(np.zeros((4, 4), bool))


def test_the_crop_grid_camera_sees_each_point_at_its_crop_pixel():
    """A point projects with the grid camera to its crop coordinates (frame_to_crop_matrix) plus the offset."""
    from xsection_toolkit.dataset_spec.camera import project

    K = np.array([[500.0, 0, 310.0], [0, 520.0, 250.0], [0, 0, 1]])
    pts = np.array([[0.05, -0.03, 0.6], [-0.2, 0.1, 1.3], [0.0, 0.0, 0.4]])
    for box in [(400.0, 60.0, 592.0, 204.0), (-30.5, 300.2, 170.5, 450.95), (10.0, 10.0, 74.0, 58.0)]:
        Kg, (gw, gh), (a0, b0, a1, b1) = crop.crop_grid_camera(K, 640, 480, box, (128, 96))
        assert (a1 - a0, b1 - b0) == (128, 96) and 0 <= a0 and a1 <= gw and 0 <= b0 and b1 <= gh
        assert -0.5 <= Kg[0, 2] <= gw - 0.5 and -0.5 <= Kg[1, 2] <= gh - 0.5  # a camera check_intrinsics accepts
        uv_frame = project(K, pts)
        want = uv_frame @ crop.frame_to_crop_matrix(box, (128, 96))[:, :2].T + crop.frame_to_crop_matrix(box, (128, 96))[:, 2]
        np.testing.assert_allclose(project(Kg, pts) - [a0, b0], want, atol=1e-9)


def test_region_in_crop_covers_the_region_and_stays_in_the_crop():
    box, size = (100.0, 50.0, 292.0, 194.0), (128, 96)  # 1.5 frame px per crop px
    assert crop.region_in_crop((130, 80, 250, 170), box, size) == (20, 20, 100, 80)
    assert crop.region_in_crop((131, 81, 250, 171), box, size) == (20, 20, 100, 81)
    assert crop.region_in_crop((0, 0, 640, 480), box, size) == (0, 0, 128, 96)
    assert crop.region_in_crop((300, 0, 400, 40), box, size) is None


def test_composite_rgb_crop_is_black_past_the_frame_edge_like_a_frame_crop():
    """A crop box reaching past the frame: an object rendered on the crop grid sees on past the frame's edge,
    but the stored crop is black there, as a frame-grid render (zero outside the frame) resampled would be."""
    from xsection_toolkit.pipelines import compose

    box, size = (-64.0, 0.0, 192.0, 192.0), (128, 96)  # the left quarter of the crop lies outside the frame
    obj = np.full((96, 128, 3), 200, np.uint8)
    alpha = np.ones((96, 128), np.float32)
    bg = np.full((480, 640, 3), 50, np.uint8)
    out = compose.composite_rgb_crop(obj, alpha, bg, box, size)
    assert np.all(out[:, :31] == 0) and np.all(out[:, 33:] == 200)
    half = compose.composite_rgb_crop(obj, np.full((96, 128), 0.5, np.float32), bg, box, size)
    assert np.all(half[:, :31] == 0) and np.all(half[:, 33:] == 125)  # 0.5 * 200 + 0.5 * 50
    assert np.all(compose.composite_rgb_crop(obj, np.zeros_like(alpha), bg, box, size)[:, 33:] == 50)


@pytest.mark.parametrize("cover", ["rectangle", "none", "whole", "corners"])
def test_composite_blends_only_where_the_object_is_and_equals_the_whole_frame_blend(cover):
    """``compose.composite`` blends the rectangle alpha covers; the result is the whole-frame alpha-over."""
    from xsection_toolkit.pipelines import compose

    rng = np.random.default_rng(3)
    h, w = 48, 64
    obj = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    bg = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    alpha = np.zeros((h, w), np.float32)
    if cover == "rectangle":
        alpha[10:30, 20:41] = rng.random((20, 21), dtype=np.float32)
    elif cover == "whole":
        alpha[:] = rng.random((h, w), dtype=np.float32)
    elif cover == "corners":  # two far-apart pixels span the whole frame
        alpha[0, 0], alpha[-1, -1] = 0.25, 1.0
    a = alpha[..., None]
    expected = np.clip(a * obj.astype(np.float32) + (1 - a) * bg.astype(np.float32) + 0.5, 0, 255).astype(np.uint8)
    depth = np.where(alpha > 0.5, 1.0, 0.0).astype(np.float32)
    rgb, _, _ = compose.composite(obj, alpha, depth, alpha > 0.5, bg, np.full((h, w), 2.0, np.float32))
    np.testing.assert_array_equal(rgb, expected)
    assert rgb is not bg and not np.shares_memory(rgb, bg)
