"""Multi-layer fusion: ``TSDFVolume.integrate(intervals_m=...)`` against a per-ray reference of the documented rule."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import trimesh
from fusion_reference import running_average, voxel_pixels

from xsection_toolkit.dataset_spec.camera import look_at
from xsection_toolkit.fusion import OutOfBoundsWarning, TSDFVolume
from xsection_toolkit.fusion import synthetic as syn

K = np.array([[300.0, 0.0, 79.0], [0.0, 300.0, 59.0], [0.0, 0.0, 1.0]])
W, H = 160, 120
COLUMN = pytest.mark.filterwarnings("ignore::xsection_toolkit.fusion.OutOfBoundsWarning")


def ray_reference(z, intervals, tau, carve=False):
    """The rule for one voxel at planar depth ``z`` on a ray with ``intervals`` [(entry, exit), ...] (sorted, the
    zeros dropped): ``(updated, phi)``, written from its description, case by case.

    phi is the signed distance along the ray to the nearest surface of the union of the intervals (negative inside
    an interval, and behind a zero-length last interval, which is a surface with an unknown back), divided by tau
    and clipped to [-1, 1]; the ray is updated up to the last exit + tau (the last entry + tau for a zero-length
    last interval), everywhere with ``carve`` behind a last interval that has a back.
    """
    if not intervals:
        return False, None
    e_last, x_last = intervals[-1]
    open_back = x_last == e_last
    limit = e_last + tau if open_back else (np.inf if carve else x_last + tau)
    if z > limit:
        return False, None
    dist = np.inf
    inside = False
    for e, x in intervals:
        if e == x:  # the open last surface: in front of it, or "inside" behind it
            if z >= e:
                inside, dist = True, min(dist, z - e)
            else:
                dist = min(dist, e - z)
        elif e <= z <= x:
            inside = True
            dist = min(z - e, x - z)
            break
        else:
            dist = min(dist, e - z if z < e else z - x)
    phi = -dist / tau if inside else dist / tau
    return True, float(min(1.0, max(-1.0, phi)))


def column_volume(tau, **kw):
    """One voxel column on the optical axis of a camera at the origin looking along +z (world = camera frame)."""
    vs = 0.01
    return TSDFVolume((-vs / 2, -vs / 2, 0.5), (vs / 2, vs / 2, 2.5), vs, tau, device="cpu", **kw)


def constant_intervals(intervals, layers):
    iv = np.zeros((H, W, layers, 2), np.float32)
    for k, (e, x) in enumerate(intervals):
        iv[:, :, k] = (e, x)
    return iv


RAYS = {
    "one": [(1.0, 1.4)],
    "tube wall": [(0.9, 1.0), (1.6, 1.7)],  # two walls, a wide gap
    "three, narrow gap": [(0.8, 1.0), (1.06, 1.3), (1.8, 1.85)],  # gap 0.06 < 2 tau, a thin last wall
    "touching": [(1.0, 1.2), (1.2, 1.5)],
    "open last": [(0.9, 1.1), (1.7, 1.7)],  # a surface with an unknown back behind a solid
    "thin": [(1.0, 1.03)],  # the overlap case
}


@COLUMN
@pytest.mark.parametrize("carve", [False, True])
@pytest.mark.parametrize("name", list(RAYS))
def test_column_profile_equals_the_per_ray_reference(name, carve):
    tau = 0.05
    rays = RAYS[name]
    vol = column_volume(tau, carve_behind=carve)
    vol.integrate(None, K, np.eye(4), intervals_m=constant_intervals(rays, 4))
    rays32 = [(float(np.float32(e)), float(np.float32(x))) for e, x in rays]
    z = vol.grid.axis_centers(2)
    ref = [ray_reference(zz, rays32, tau, carve) for zz in z]
    upd = np.array([u for u, _ in ref])
    assert upd.any() and np.array_equal(vol.weight[0, 0] > 0, upd)
    np.testing.assert_allclose(vol.tsdf[0, 0][upd], [p for u, p in ref if u], atol=5e-6)
    assert np.all(vol.tsdf[0, 0][~upd] == 1.0)


@COLUMN
def test_tube_wall_gap_is_free_space_and_first_layer_leaves_it_unknown():
    tau = 0.02
    walls = [(1.0, 1.05), (1.4, 1.45)]
    two = column_volume(tau)
    two.integrate(None, K, np.eye(4), intervals_m=constant_intervals(walls, 2))
    one = column_volume(tau)
    one.integrate(None, K, np.eye(4), intervals_m=constant_intervals(walls[:1], 1))
    z = two.grid.axis_centers(2)
    gap = (z > 1.05 + tau) & (z < 1.4 - tau)
    walls_in = ((z > 1.0 + tau) & (z < 1.05 - tau)) | ((z > 1.4 + tau) & (z < 1.45 - tau))
    assert gap.sum() > 20 and walls_in.sum() >= 2
    assert np.all(two.weight[0, 0][gap] > 0) and np.all(two.tsdf[0, 0][gap] == 1.0)
    assert np.all(two.tsdf[0, 0][walls_in] == -1.0)
    assert np.all(two.weight[0, 0][z > 1.45 + tau] == 0)  # unknown behind the last exit's ramp
    assert np.all(one.weight[0, 0][z > 1.05 + tau] == 0)  # first layer: the gap and far wall stay unknown
    # Occupancy ("paper" rule, tsdf < 1): both walls, not the gap.
    occ = two.occupancy("paper")[0, 0]
    assert not occ[gap].any() and occ[walls_in].all()
    assert not one.occupancy("paper")[0, 0][z > 1.4].any()


def scene(rng):
    spheres = [syn.Sphere(tuple(rng.uniform(-0.15, 0.15, 3) + [0, 0, 0.15]), float(rng.uniform(0.04, 0.12)))
               for _ in range(4)]
    R = trimesh.transformations.random_rotation_matrix(rng.random(3))
    R[:3, 3] = rng.uniform(-0.1, 0.1, 3)
    return spheres, [syn.Box(tuple(rng.uniform(0.02, 0.08, 3)), R)]


def brute_force(T, Wt, grid, tau, iv, K, world_from_camera, mask=None, wn=1.0, carve=False):
    """Every voxel, no culling: the rule vectorised (min over intervals of max(front, back), clipped)."""
    z, ui, vi, ok = voxel_pixels(grid, K, world_from_camera, iv.shape[1], iv.shape[0])
    ray = iv[vi, ui].astype(np.float64)  # (N, L, 2)
    e, x = ray[..., 0], ray[..., 1]
    present = e > 0
    prof = np.where(x > e, np.maximum(e - z[:, None], z[:, None] - x), e - z[:, None]) / tau
    phi = np.clip(np.where(present, prof, np.inf).min(axis=1), -1, 1)
    last = np.maximum(present.sum(axis=1) - 1, 0)
    el, xl = np.take_along_axis(e, last[:, None], 1)[:, 0], np.take_along_axis(x, last[:, None], 1)[:, 0]
    limit = np.where(xl > el, np.inf if carve else xl + tau, el + tau)
    upd = ok & present[:, 0] & (z <= limit)
    if mask is not None:
        upd &= mask[vi, ui]
    return running_average(T, Wt, upd, phi, wn)


@pytest.mark.parametrize("trial", range(4))
def test_block_culling_equals_the_per_voxel_rule_with_intervals(trial):
    rng = np.random.default_rng(300 + trial)
    vs = 0.015
    bmin = np.array([-0.3, -0.3, -0.1])
    bmax = bmin + vs * (np.array([40, 38, 30]) + rng.integers(0, 8, 3))
    tau = vs * float(rng.uniform(1, 4))
    carve = trial == 1
    layers = (2, 3, 4, 2)[trial]
    vol = TSDFVolume(bmin, bmax, vs, tau, carve_behind=carve, device="cpu")
    T_ref, W_ref = vol.tsdf.astype(np.float64), vol.weight.astype(np.float64)
    spheres, boxes = scene(rng)
    multi = 0
    for f in range(3):
        eye = rng.uniform(-1, 1, 3)
        eye = eye / np.linalg.norm(eye) * rng.uniform(0.6, 1.0)
        eye[2] = abs(eye[2]) + 0.2
        pose = look_at(eye, rng.uniform(-0.05, 0.05, 3) + [0, 0, 0.15])
        iv = syn.render_intervals(K, W, H, pose, layers, spheres, boxes)
        multi += int(np.count_nonzero(iv[:, :, 1:, 0] > 0))
        mask = None if trial != 3 else np.arange(W)[None, :].repeat(H, 0) % 3 != 0
        wn = float(rng.uniform(0.5, 2.0))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", OutOfBoundsWarning)
            vol.integrate(None, K, pose, intervals_m=iv, mask=mask, weight=wn)
        T_ref, W_ref = brute_force(T_ref, W_ref, vol.grid, tau, iv, K, pose, mask, wn, carve)
    assert multi > 500, "the scene must put several intervals on many rays"
    assert (W_ref > 0).sum() > 2000
    differ = (np.abs(vol.weight - W_ref) > 1e-4) | (np.abs(vol.tsdf - T_ref) > 1e-4)
    assert differ.sum() <= 3, f"{differ.sum()} voxels differ from the per-voxel rule"
    assert np.abs(vol.tsdf[~differ] - T_ref[~differ]).max() < 2e-5


def thickness_and_intervals(rng, quantise):
    spheres, boxes = scene(rng)
    pose = look_at([0.5, -0.4, 0.6], (0, 0, 0.1))
    fr = syn.render(K, W, H, pose, spheres, boxes, [syn.Plane((0, 0, -0.05), (0, 0, 1))])
    depth, thick = fr.depth, fr.thickness
    if quantise:  # multiples of 2^-16 m below 4 m: depth + thickness is exact in float32
        depth = (np.round(depth * 2**16) / 2**16).astype(np.float32)
        thick = (np.round(thick * 2**16) / 2**16).astype(np.float32)
    iv = np.zeros((H, W, 1, 2), np.float32)
    iv[..., 0, 0] = depth
    iv[..., 0, 1] = np.where(depth > 0, depth.astype(np.float64) + thick, 0)
    return pose, depth, thick, iv


@pytest.mark.filterwarnings("ignore::xsection_toolkit.fusion.OutOfBoundsWarning")
@pytest.mark.parametrize("carve", [False, True])
def test_one_layer_equals_the_thickness_route(carve):
    """L = 1 with intervals (d, d + t) ((d, d) on the plane, where t == 0) is the thickness update: bit for bit
    where d + t is exact in float32, within float32 rounding of the exit otherwise."""
    rng = np.random.default_rng(7)
    kw = dict(carve_behind=carve, device="cpu")
    for quantise in (True, False):
        a = TSDFVolume((-0.3, -0.3, -0.1), (0.3, 0.3, 0.4), 0.01, 0.025, **kw)
        b = TSDFVolume((-0.3, -0.3, -0.1), (0.3, 0.3, 0.4), 0.01, 0.025, **kw)
        for _ in range(2):
            pose, depth, thick, iv = thickness_and_intervals(rng, quantise)
            a.integrate(depth, K, pose, thickness_m=thick)
            b.integrate(None, K, pose, intervals_m=iv)
        assert np.count_nonzero(thick == 0) and np.count_nonzero(thick > 0)
        if quantise:
            np.testing.assert_array_equal(a.weight, b.weight)
            np.testing.assert_array_equal(a.tsdf, b.tsdf)
        else:
            np.testing.assert_array_equal(a.weight > 0, b.weight > 0)
            np.testing.assert_allclose(a.tsdf, b.tsdf, atol=1e-5)


@COLUMN
def test_zeros_mean_no_interval():
    tau = 0.05
    empty = column_volume(tau)
    st = empty.integrate(None, K, np.eye(4), intervals_m=np.zeros((H, W, 3, 2), np.float32))
    assert st.voxels_updated == 0 and np.all(empty.weight == 0)
    # Trailing zero layers change nothing: L = 3 with one interval is the L = 1 volume.
    a, b = column_volume(tau), column_volume(tau)
    a.integrate(None, K, np.eye(4), intervals_m=constant_intervals([(1.0, 1.3)], 1))
    b.integrate(None, K, np.eye(4), intervals_m=constant_intervals([(1.0, 1.3)], 3))
    np.testing.assert_array_equal(a.tsdf, b.tsdf)
    np.testing.assert_array_equal(a.weight, b.weight)


def bad(cells, layers=2):
    """Two good intervals on every pixel, with ``cells`` {(layer, 0 entry | 1 exit): value} set on pixel (5, 7)."""
    iv = constant_intervals([(1.0, 1.2), (1.5, 1.6)][:layers], layers)
    for (k, j), val in cells.items():
        iv[5, 7, k, j] = val
    return iv


@pytest.mark.parametrize("iv, match", [
    (np.zeros((H, W, 2), np.float32), r"expected shape \(H, W, L, 2\)"),
    (np.zeros((H, W, 0, 2), np.float32), r"expected shape .* with L >= 1 .*got \(120, 160, 0, 2\)"),
    (np.zeros((H, W, 2, 3), np.float32), r"expected shape \(H, W, L, 2\)"),
    (np.zeros((H, W, 1, 2), bool), "expected a float array"),
    (bad({(0, 1): 0.9}), r"1 intervals with entry > exit \(first at \[row, col, layer\] = \[5, 7, 0\]\)"),
    (bad({(1, 0): 1.1}), r"overlapping or unsorted.*\[5, 7, 1\]"),
    (bad({(0, 0): 0.0}), r"exits without an entry"),
    (bad({(0, 0): 0.0, (0, 1): 0.0}), r"intervals after a missing one.*\[5, 7, 1\]"),
    (bad({(0, 1): 1.0}), r"zero-length intervals .* before another interval"),
    (bad({(1, 1): np.nan}), "NaN or infinite"),
    (bad({(1, 1): -1.0}), "negative values"),
])
def test_bad_intervals_fail_clearly(iv, match):
    vol = column_volume(0.05)
    with pytest.raises(ValueError, match=r"intervals_m: (1 )?" + match):
        vol.integrate(None, K, np.eye(4), intervals_m=iv)
    assert np.all(vol.weight == 0), "nothing fused from a rejected frame"


def test_intervals_exclude_depth_thickness_and_sigma():
    vol = column_volume(0.05)
    iv = constant_intervals([(1.0, 1.2)], 1)
    img = np.ones((H, W), np.float32)
    with pytest.raises(ValueError, match="depth_m: cannot be combined with intervals_m .*depth_m=None"):
        vol.integrate(img, K, np.eye(4), intervals_m=iv)
    with pytest.raises(ValueError, match="thickness_m: cannot be combined with intervals_m"):
        vol.integrate(None, K, np.eye(4), thickness_m=img, intervals_m=iv)
    with pytest.raises(ValueError, match="thickness_sigma_m: cannot be combined with intervals_m"):
        vol.integrate(None, K, np.eye(4), thickness_sigma_m=img, intervals_m=iv)
    with pytest.raises(ValueError, match="depth_m: required"):
        vol.integrate(None, K, np.eye(4))
    with pytest.raises(ValueError, match=r"mask: shape \(3, 3\) does not match"):
        vol.integrate(None, K, np.eye(4), intervals_m=iv, mask=np.ones((3, 3), bool))
    assert np.all(vol.weight == 0)


def test_render_intervals_merges_overlapping_solids():
    pose = look_at([0.0, 0.0, 1.0], (0, 0, 0), up=(0, 1, 0))  # looking down -z, the optical axis through x = y = 0
    s = [syn.Sphere((0, 0, 0.2), 0.1), syn.Sphere((0, 0, 0.05), 0.1), syn.Sphere((0, 0, -0.3), 0.05)]
    iv = syn.render_intervals(K, W, H, pose, 3, s)
    np.testing.assert_allclose(iv[59, 79], [[0.7, 1.05], [1.25, 1.35], [0, 0]], atol=1e-6)
    np.testing.assert_array_equal(syn.render_intervals(K, W, H, pose, 1, s[:1])[..., 0, 0],
                                  syn.render(K, W, H, pose, s[:1]).depth)


@COLUMN
def test_object_intervals_drop_the_table_follow_the_depth_and_mend_rounding():
    from xsection_toolkit.experiments.fusion_eval import object_intervals

    layers = np.zeros((1, 5, 3, 2), np.float32)
    layers[0, 0] = [(1.0, 1.1), (1.3, 1.4), (1.5, 1.54)]  # mug walls, then the table (top at 1.5)
    layers[0, 1] = [(1.0, 1.1), (1.3, 1.4), (0, 0)]
    layers[0, 2] = [(1.0, 1.2), (1.19999, 1.4), (1.5, 1.6)]  # consecutive intervals overlapping by rounding
    layers[0, 3] = [(1.0, 1.1), (1.2, 1.3), (0, 0)]  # outside the mask
    layers[0, 4] = [(1.0, 1.1), (1.2, 1.2), (1.3, 1.4)]  # a grazing zero-length interval in the middle
    depth = np.array([[1.0, 1.01, 1.0, 1.0, 1.0]], np.float32)  # pixel 1: 1 cm of depth noise
    mask = np.array([[True, True, True, False, True]])
    cut = np.full((1, 5), 1.5)
    iv, mended = object_intervals(layers, depth, mask, cut)
    np.testing.assert_allclose(iv[0, 0], [(1.0, 1.1), (1.3, 1.4), (0, 0)], atol=1e-6)
    np.testing.assert_allclose(iv[0, 1], [(1.01, 1.11), (1.31, 1.41), (0, 0)], atol=1e-6)
    np.testing.assert_allclose(iv[0, 2], [(1.0, 1.19999), (1.19999, 1.4), (0, 0)], atol=1e-6)
    assert np.all(iv[0, 3] == 0)
    np.testing.assert_allclose(iv[0, 4], [(1.0, 1.1), (1.3, 1.4), (0, 0)], atol=1e-6)
    assert mended == 1
    vol = column_volume(0.05)
    for j in range(5):  # every result is a valid integrate() input
        vol.integrate(None, K, np.eye(4), intervals_m=np.broadcast_to(iv[:, j:j + 1], (H, W, 3, 2)))
    assert vol.frames_integrated == 4  # pixel 3 (outside the mask) has no interval


def test_tabletop_slots_refuse_intersecting_objects(tmp_path):
    from xsection_toolkit.pipelines.tabletop import TabletopConfig, sequence_scenes

    cfg = TabletopConfig(objects=("bowl", "mug"), frames=2, layers=3, slots=((0.0, 0.0), (0.12, 0.0)))
    with pytest.raises(ValueError, match=r"slots: bowl at \(0.0, 0.0\) and mug at \(0.12, 0.0\) may intersect"):
        sequence_scenes(cfg, tmp_path)
    scenes, _ = sequence_scenes(TabletopConfig(objects=("bowl", "mug"), frames=2, layers=3,
                                               slots=((0.0, 0.0), (0.15, 0.0))), tmp_path)
    assert scenes[0].render.layers == 3
    with pytest.raises(ValueError, match="layers: must be an integer >= 1"):
        sequence_scenes(TabletopConfig(layers=0), tmp_path)
