"""Fuser: the paper's thickness TSDF, the DF baseline, ground-truth voxelisation and the 3-D metrics.

Scenes are analytic (ray / sphere, box and plane intersections through ``xsection_toolkit.dataset_spec.camera.pixel_rays``), so every
expected value is known exactly. CPU only; Open3D is used as the reference TSDF when it imports.
"""

from __future__ import annotations

import csv
import json
import math
import warnings

import numpy as np
import pytest
import trimesh
from conftest import require
from fusion_reference import running_average, voxel_pixels

from xsection_toolkit.dataset_spec.camera import CameraError, look_at
from xsection_toolkit.fusion import (
    FREE,
    OCCUPIED,
    UNKNOWN,
    FusionEvaluator,
    OutOfBoundsWarning,
    TSDFVolume,
    VoxelGrid,
    occupancy_metrics,
    voxelize_mesh,
    voxelize_meshes,
    ycbv_grid,
    ycbv_ground_truth,
    ycbv_world_from_camera,
    ycbv_world_from_object,
)
from xsection_toolkit.fusion import synthetic as syn
from xsection_toolkit.fusion.mesh import surface_nets

K_SMALL = np.array([[300.0, 0.0, 79.0], [0.0, 300.0, 59.0], [0.0, 0.0, 1.0]])
W_SMALL, H_SMALL = 160, 120
K_MID = np.array([[400.0, 0.0, 159.0], [0.0, 400.0, 119.0], [0.0, 0.0, 1.0]])
W_MID, H_MID = 320, 240


def host_volume(*args, **kwargs):
    """A volume on the numba CPU engine (the only engine; what device="auto" selects on every machine)."""
    return TSDFVolume(*args, device="cpu", **kwargs)


# ----------------------------------------------------------------------------------------------------------------
# A brute-force reference of the documented per-voxel rule (float64, every voxel, no culling)


def reference_integrate(T, Wt, grid, tau, depth, K, world_from_camera, thickness=None, mask=None, wn=1.0,
                        carve_behind=False):
    H, W = depth.shape
    z, ui, vi, ok = voxel_pixels(grid, K, world_from_camera, W, H)
    d = depth[vi, ui].astype(np.float64)
    valid = ok & (d > 0)
    if mask is not None:
        valid &= mask[vi, ui]
    t = thickness[vi, ui].astype(np.float64) if thickness is not None else np.zeros_like(d)
    front = np.clip((d - z) / tau, -1, 1)
    back = np.clip((z - d - t) / tau, -1, 1)
    thick = t > 0
    phi = np.where(thick, np.maximum(front, back), front)
    limit = np.where(thick, np.inf if carve_behind else d + t + tau, d + tau)
    upd = valid & (z <= limit)
    return running_average(T, Wt, upd, phi, wn)


def paper_phi(z, d, t, tau):
    """The paper's equation, case by case (valid for t >= 2 tau)."""
    if z <= d - tau:
        return 1.0
    if z < d + tau:
        return (d - z) / tau
    if z <= d + t - tau:
        return -1.0
    if z < d + t + tau:
        return (d + t - z) / -tau
    return 1.0


# ----------------------------------------------------------------------------------------------------------------
# The per-ray profile


COLUMN = pytest.mark.filterwarnings("ignore::xsection_toolkit.fusion.OutOfBoundsWarning")  # the frame is wider than 1 voxel


def column_volume(tau, **kw):
    """One voxel column on the optical axis of a camera at the origin looking along +z (world = camera frame)."""
    vs = 0.01
    return host_volume((-vs / 2, -vs / 2, 0.5), (vs / 2, vs / 2, 2.5), vs, tau, **kw)


def column_frame(d, t):
    depth = np.full((H_SMALL, W_SMALL), d, np.float32)
    thick = np.full((H_SMALL, W_SMALL), t, np.float32)
    return depth, thick


@COLUMN
@pytest.mark.parametrize("d, t", [(1.0034, 0.5), (1.2, 0.1), (0.9, 0.731)])
def test_single_ray_reproduces_the_papers_profile(d, t):
    tau = 0.05
    vol = column_volume(tau)
    depth, thick = column_frame(d, t)
    vol.integrate(depth, K_SMALL, np.eye(4), thickness_m=thick)
    z = vol.grid.axis_centers(2)
    d32, t32 = float(np.float32(d)), float(np.float32(t))
    upd = z <= d32 + t32 + tau
    expected = np.array([paper_phi(zz, d32, t32, tau) for zz in z])
    assert np.array_equal(vol.weight[0, 0] > 0, upd), "updated exactly up to d + t + tau, nothing behind"
    np.testing.assert_allclose(vol.tsdf[0, 0][upd], expected[upd], atol=5e-6)
    assert np.all(vol.tsdf[0, 0][~upd] == 1.0) and np.all(vol.weight[0, 0][~upd] == 0)


@COLUMN
def test_overlap_case_is_a_v_with_zero_crossings_at_both_surfaces():
    tau, d, t = 0.05, 1.0, 0.04  # t < 2 tau: the ramps overlap
    vol = column_volume(tau)
    depth, thick = column_frame(d, t)
    vol.integrate(depth, K_SMALL, np.eye(4), thickness_m=thick)
    z = vol.grid.axis_centers(2)
    d32, t32 = float(np.float32(d)), float(np.float32(t))
    expected = np.maximum(np.clip((d32 - z) / tau, -1, 1), np.clip((z - d32 - t32) / tau, -1, 1))
    upd = z <= d32 + t32 + tau
    np.testing.assert_allclose(vol.tsdf[0, 0][upd], expected[upd], atol=5e-6)
    col = vol.tsdf[0, 0]
    # Minimum -t / (2 tau) at the centre d + t / 2 (voxel centres at 1.015 and 1.025 straddle it symmetrically).
    assert col.min() == pytest.approx(-t / (2 * tau) + 0.005 / tau, abs=1e-5)
    assert z[np.argmin(col)] == pytest.approx(d + t / 2, abs=0.0051)
    # Zero crossings, by linear interpolation, exactly at the front and back surfaces.
    s = np.flatnonzero(np.diff(np.sign(col[upd])) != 0)
    zc = [z[i] + (z[i + 1] - z[i]) * col[i] / (col[i] - col[i + 1]) for i in s]
    np.testing.assert_allclose(zc, [d, d + t], atol=1e-5)


@COLUMN
def test_df_pixel_updates_only_up_to_d_plus_tau():
    tau, d = 0.05, 1.0034
    for thickness in (None, 0.0):  # no thickness image, or thickness 0 at the pixel: standard TSDF
        vol = column_volume(tau)
        depth, thick = column_frame(d, 0.0)
        vol.integrate(depth, K_SMALL, np.eye(4), thickness_m=None if thickness is None else thick)
        z = vol.grid.axis_centers(2)
        d32 = float(np.float32(d))
        upd = z <= d32 + tau
        assert np.array_equal(vol.weight[0, 0] > 0, upd)
        np.testing.assert_allclose(vol.tsdf[0, 0][upd], np.clip((d32 - z[upd]) / tau, -1, 1), atol=5e-6)


@COLUMN
def test_carve_behind_writes_plus_one_behind_the_object():
    tau, d, t = 0.05, 1.0, 0.3
    vol = column_volume(tau, carve_behind=True)
    depth, thick = column_frame(d, t)
    vol.integrate(depth, K_SMALL, np.eye(4), thickness_m=thick)
    z = vol.grid.axis_centers(2)
    assert np.all(vol.weight[0, 0] == 1)
    assert np.all(vol.tsdf[0, 0][z > d + t + tau] == 1.0)


@COLUMN
def test_pixels_without_depth_or_outside_mask_do_not_update():
    vol = column_volume(0.05)
    depth, thick = column_frame(1.0, 0.3)
    depth[59, 79] = 0.0  # the column's pixel
    vol.integrate(depth, K_SMALL, np.eye(4), thickness_m=thick)
    assert np.all(vol.weight == 0)
    depth, thick = column_frame(1.0, 0.3)
    mask = np.ones(depth.shape, bool)
    mask[59, 79] = False
    vol.integrate(depth, K_SMALL, np.eye(4), thickness_m=thick, mask=mask)
    assert np.all(vol.weight == 0)
    vol.integrate(depth, K_SMALL, np.eye(4), thickness_m=thick, mask=~mask)
    assert np.any(vol.weight > 0)


@COLUMN
def test_a_voxel_takes_the_nearest_pixel_not_the_floor():
    """Voxels projecting within half a pixel of the one pixel with depth update; the others do not. Rounding
    down (floor) instead of to the nearest pixel centre shifts this window by half a pixel."""
    vs = 0.1 / 300  # a tenth of a pixel at 1 m for fx = 300
    vol = host_volume((-1.5 / 300, -vs / 2, 0.99), (1.5 / 300, vs / 2, 1.01), vs, 0.05)
    depth = np.zeros((H_SMALL, W_SMALL), np.float32)
    depth[59, 79] = 1.0  # the principal point's pixel only
    vol.integrate(depth, K_SMALL, np.eye(4))
    c = vol.grid.centers()
    offset = K_SMALL[0, 0] * c[..., 0] / c[..., 2] + K_SMALL[0, 2] - 79  # pixels from that pixel's centre
    near, far = np.abs(offset) < 0.45, np.abs(offset) > 0.55
    assert near.sum() > 100 and (far & (offset < 0)).sum() > 100 and (far & (offset > 0)).sum() > 100
    assert np.all(vol.weight[near] > 0) and np.all(vol.weight[far] == 0)


@COLUMN
def test_weighted_running_average():
    vol = column_volume(0.05)
    z = vol.grid.axis_centers(2)
    i = int(np.argmin(np.abs(z - 1.0)))  # a voxel in both frames' front ramps
    d1, d2 = 1.02, 0.99
    vol.integrate(*column_frame(d1, 0.0)[:1], K_SMALL, np.eye(4), weight=1.0)
    vol.integrate(*column_frame(d2, 0.0)[:1], K_SMALL, np.eye(4), weight=3.0)
    p1 = (float(np.float32(d1)) - z[i]) / 0.05
    p2 = (float(np.float32(d2)) - z[i]) / 0.05
    assert vol.weight[0, 0, i] == 4.0
    assert vol.tsdf[0, 0, i] == pytest.approx((p1 + 3 * p2) / 4, abs=1e-6)


# ----------------------------------------------------------------------------------------------------------------
# The fast path equals the per-voxel rule


def random_scene(rng):
    spheres = [syn.Sphere(tuple(rng.uniform(-0.2, 0.2, 3) + [0, 0, 0.2]), float(rng.uniform(0.05, 0.2)))
               for _ in range(3)]
    R = trimesh.transformations.random_rotation_matrix(rng.random(3))
    R[:3, 3] = rng.uniform(-0.15, 0.15, 3)
    boxes = [syn.Box(tuple(rng.uniform(0.03, 0.12, 3)), R)]
    return spheres, boxes, [syn.Plane((0.0, 0.0, -0.1), (0.0, 0.0, 1.0))]


@pytest.mark.parametrize("trial", range(7))
def test_block_culling_equals_brute_force_per_voxel_rule(trial):
    rng = np.random.default_rng(100 + trial)
    vs = 0.02
    bmin = np.array([-0.5, -0.5, -0.2])
    bmax = bmin + vs * (np.array([40, 36, 32]) + rng.integers(0, 8, 3))  # shapes off the 8-voxel blocks too
    K = K_SMALL
    if trial == 6:  # a narrow frustum in a larger grid: most blocks are culled
        bmin, bmax, vs = np.array([-0.8, -0.8, -0.4]), np.array([0.8, 0.7, 0.9]), 0.0125
        K = np.array([[700.0, 0.0, 79.0], [0.0, 700.0, 59.0], [0.0, 0.0, 1.0]])
    tau = vs * float(rng.uniform(1, 5))
    carve = trial == 2
    vol = host_volume(bmin, bmax, vs, tau, carve_behind=carve)
    T_ref = vol.tsdf.astype(np.float64)
    W_ref = vol.weight.astype(np.float64)
    spheres, boxes, planes = random_scene(rng)
    for f in range(3):
        if trial == 3:
            eye = rng.uniform(-0.3, 0.3, 3) + [0, 0, 0.3]  # camera inside the grid: blocks behind and beside it
        else:
            eye = rng.uniform(-1, 1, 3)
            eye = eye / np.linalg.norm(eye) * rng.uniform(0.8, 1.6)
            eye[2] = abs(eye[2]) + 0.2
        pose = look_at(eye, rng.uniform(-0.1, 0.1, 3))
        fr = syn.render(K, W_SMALL, H_SMALL, pose, spheres, boxes, planes)
        thick = fr.thickness if trial != 1 else None
        mask = fr.instance != 5 if trial == 4 else None
        wn = float(rng.uniform(0.5, 2.0))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", OutOfBoundsWarning)
            vol.integrate(fr.depth, K, pose, thickness_m=thick, mask=mask, weight=wn)
        T_ref, W_ref = reference_integrate(T_ref, W_ref, vol.grid, tau, fr.depth, K, pose, thick, mask, wn, carve)
    assert (W_ref > 0).sum() > 500
    # The kernel sums per-voxel offsets, the reference multiplies by the inverse pose (both float64): a voxel centre
    # within rounding of a pixel border may round the other way.
    differ = (np.abs(vol.weight - W_ref) > 1e-4) | (np.abs(vol.tsdf - T_ref) > 1e-4)
    assert differ.sum() <= 3, f"{differ.sum()} voxels differ from the per-voxel rule"
    agree = ~differ
    assert np.abs(vol.tsdf[agree] - T_ref[agree]).max() < 2e-5


def test_worker_threads_give_identical_volumes():
    rng = np.random.default_rng(11)
    spheres, boxes, planes = random_scene(rng)
    vols = [host_volume((-0.5, -0.5, -0.2), (0.42, 0.38, 0.5), 0.01, 0.03, threads=n) for n in (1, 3)]
    for f in range(2):
        pose = look_at(rng.uniform(0.6, 1.0, 3), (0, 0, 0))
        fr = syn.render(K_MID, W_MID, H_MID, pose, spheres, boxes, planes)
        for v in vols:
            v.integrate(fr.depth, K_MID, pose, thickness_m=fr.thickness)
    np.testing.assert_array_equal(vols[0].tsdf, vols[1].tsdf)
    np.testing.assert_array_equal(vols[0].weight, vols[1].weight)


def test_volumes_fused_from_two_python_threads_at_once_match_sequential_fusion():
    from concurrent.futures import ThreadPoolExecutor

    rng = np.random.default_rng(12)
    spheres, boxes, planes = random_scene(rng)
    poses = [look_at(rng.uniform(0.6, 1.0, 3), (0, 0, 0)) for _ in range(3)]
    frames = [syn.render(K_MID, W_MID, H_MID, T, spheres, boxes, planes) for T in poses]

    def fuse(threads):
        vol = host_volume((-0.5, -0.5, -0.2), (0.42, 0.38, 0.5), 0.01, 0.03, threads=threads)
        for fr in frames:
            vol.integrate(fr.depth, K_MID, fr.world_from_camera, thickness_m=fr.thickness)
        return vol

    alone = fuse(2)
    with ThreadPoolExecutor(2) as ex:
        both = list(ex.map(fuse, (2, 2)))
    for vol in both:
        np.testing.assert_array_equal(vol.weight, alone.weight)
        np.testing.assert_array_equal(vol.tsdf, alone.tsdf)


def test_auto_and_cpu_select_the_numba_engine_on_every_machine():
    for kw in ({}, {"device": "auto"}, {"device": "cpu"}):
        vol = TSDFVolume((0, 0, 0), (0.4, 0.4, 0.4), 0.02, 0.06, **kw)
        assert vol._engine.name == "numba"
        assert "engine='numba'" in repr(vol)
    for device in ("cuda", "cuda:0", "numpy", "numba", "torch", "tpu", None):
        with pytest.raises(ValueError, match=r"device: expected one of \('auto', 'cpu'\).*numba.*no GPU engine"):
            TSDFVolume((0, 0, 0), (0.4, 0.4, 0.4), 0.02, 0.06, device=device)
    with pytest.raises(ValueError, match="threads"):
        TSDFVolume((0, 0, 0), (0.4, 0.4, 0.4), 0.02, 0.06, threads=0)


# ----------------------------------------------------------------------------------------------------------------
# DF surfaces


def edge_zero_crossings(vol):
    """World points where the TSDF changes sign along voxel edges, both ends observed and inside the ramp."""
    T, ok = vol.tsdf, (vol.weight > 0) & (np.abs(vol.tsdf) < 1)
    c = [vol.grid.axis_centers(a) for a in range(3)]
    pts = []
    for a in range(3):
        s0 = [slice(None)] * 3
        s1 = [slice(None)] * 3
        s0[a], s1[a] = slice(0, -1), slice(1, None)
        t0, t1 = T[tuple(s0)], T[tuple(s1)]
        e = ok[tuple(s0)] & ok[tuple(s1)] & ((t0 < 0) != (t1 < 0))
        idx = np.argwhere(e)
        f = t0[e] / (t0[e] - t1[e])
        p = np.stack([c[b][idx[:, b]] for b in range(3)], axis=1)
        p[:, a] += f * vol.grid.voxel_size
        pts.append(p)
    return np.concatenate(pts)


def test_df_plane_zero_crossing_within_half_a_voxel():
    z0, vs = 0.0123, 0.01
    vol = host_volume((-0.3, -0.3, -0.2), (0.3, 0.3, 0.2), vs, 3 * vs)
    pose = look_at((0.4, -0.3, 0.7), (0, 0, 0))
    fr = syn.render(K_MID, W_MID, H_MID, pose, planes=[syn.Plane((0, 0, z0), (0, 0, 1))])
    vol.integrate(fr.depth, K_MID, pose)
    p = edge_zero_crossings(vol)
    assert len(p) > 1000
    err = np.abs(p[:, 2] - z0)
    assert err.max() < 0.5 * vs, f"max {err.max() / vs:.2f} voxel"


def test_df_sphere_zero_crossing_within_half_a_voxel():
    c, R, vs = np.array([0.01, -0.013, 0.02]), 0.15, 0.01
    vol = host_volume((-0.25, -0.25, -0.25), (0.25, 0.25, 0.25), vs, 3 * vs)
    eye = np.array([0.5, -0.6, 0.4])
    pose = look_at(eye, c)
    fr = syn.render(K_MID, W_MID, H_MID, pose, [syn.Sphere(tuple(c), R)])
    vol.integrate(fr.depth, K_MID, pose)
    p = edge_zero_crossings(vol)
    # Exclude the grazing rim, where a planar-z ramp no longer measures distance to the surface.
    n = (p - c) / np.linalg.norm(p - c, axis=1, keepdims=True)
    view = (eye - p) / np.linalg.norm(eye - p, axis=1, keepdims=True)
    facing = np.einsum("ij,ij->i", n, view) > 0.2
    assert facing.sum() > 500
    err = np.abs(np.linalg.norm(p[facing] - c, axis=1) - R)
    assert err.max() < 0.5 * vs, f"max {err.max() / vs:.2f} voxel"


# ----------------------------------------------------------------------------------------------------------------
# Thickness fusion against the solid voxelisation


@pytest.fixture(scope="module")
def sphere_setup():
    R, vs = 0.15, 0.01
    bmin, bmax = (-0.24, -0.24, -0.24), (0.24, 0.24, 0.24)
    grid = VoxelGrid.from_bounds(bmin, bmax, vs)
    gt = voxelize_mesh(trimesh.creation.icosphere(5, R), grid)
    return R, vs, bmin, bmax, gt


def test_single_view_gt_thickness_recovers_the_solid(sphere_setup):
    R, vs, bmin, bmax, gt = sphere_setup
    pose = look_at((0.5, -0.5, 0.3), (0, 0, 0))
    fr = syn.render(K_MID, W_MID, H_MID, pose, [syn.Sphere((0, 0, 0), R)])
    for tau, rule, bar in ((vs, "paper", 0.85), (3 * vs, "inside", 0.95)):
        ours, df = host_volume(bmin, bmax, vs, tau), host_volume(bmin, bmax, vs, tau)
        ours.integrate(fr.depth, K_MID, pose, thickness_m=fr.thickness)
        df.integrate(fr.depth, K_MID, pose)
        m_ours = occupancy_metrics(ours.occupancy(rule), gt)
        m_df = occupancy_metrics(df.occupancy(rule), gt)
        assert m_ours.iou >= bar, (rule, m_ours)
        assert m_df.iou < 0.25, (rule, m_df)
        assert m_ours.recall > 0.97


@pytest.mark.parametrize("shape", ["sphere", "box"])
def test_more_orbit_views_never_lower_thickness_iou(shape):
    vs, tau = 0.01, 0.02
    bmin, bmax = (-0.24, -0.24, -0.24), (0.24, 0.24, 0.24)
    grid = VoxelGrid.from_bounds(bmin, bmax, vs)
    if shape == "sphere":
        prims = dict(spheres=[syn.Sphere((0.0, 0.0, 0.0), 0.15)])
        gt = voxelize_mesh(trimesh.creation.icosphere(5, 0.15), grid)
    else:
        Tb = trimesh.transformations.rotation_matrix(0.4, (0, 0, 1))
        prims = dict(boxes=[syn.Box((0.12, 0.08, 0.1), Tb)])
        gt = voxelize_mesh(trimesh.creation.box((0.24, 0.16, 0.2)), grid, Tb)
    vol = host_volume(bmin, bmax, vs, tau)
    ious, paper = [], []
    for pose in syn.orbit_poses((0, 0, 0), 0.8, 8, elevation_deg=25):
        fr = syn.render(K_MID, W_MID, H_MID, pose, **prims)
        vol.integrate(fr.depth, K_MID, pose, thickness_m=fr.thickness)
        ious.append(occupancy_metrics(vol.occupancy("inside"), gt).iou)
        paper.append(occupancy_metrics(vol.occupancy("paper"), gt))
    assert min(ious) > 0.9
    assert np.all(np.diff(ious) > -0.01), ious
    assert ious[-1] >= ious[0] - 0.005
    # The documented drift of the paper's rule (TSDF < tau): recall stays complete, but the front bands of all
    # views accumulate into a shell around the object, so precision (and IoU) fall as views are added.
    assert all(m.recall > 0.97 for m in paper)
    assert paper[-1].precision < paper[0].precision


def test_weight_zero_voxels_are_unknown_not_free_or_occupied():
    vol = host_volume((-0.24, -0.24, -0.24), (0.24, 0.24, 0.24), 0.01, 0.03)
    pose = look_at((0.6, 0.0, 0.0), (0, 0, 0))
    fr = syn.render(K_MID, W_MID, H_MID, pose, [syn.Sphere((0, 0, 0), 0.15)])
    vol.integrate(fr.depth, K_MID, pose)  # DF: the sphere's far half stays unobserved
    unknown = ~vol.observed()
    assert unknown.any() and vol.observed().any()
    assert np.all(vol.tsdf[unknown] == 1.0) and np.all(vol.weight[unknown] == 0)
    state = vol.classify("inside")
    assert np.array_equal(state == UNKNOWN, unknown)
    assert np.array_equal(state == OCCUPIED, vol.occupancy("inside"))
    assert np.array_equal(state == FREE, vol.observed() & ~vol.occupancy("inside"))
    assert not np.any(vol.occupancy("inside") & unknown) and not np.any(vol.occupancy("paper") & unknown)
    with pytest.raises(ValueError, match="read-only"):
        vol.tsdf[0, 0, 0] = -1.0  # the arrays are views of the fused state, not inputs
    # The voxel right behind the sphere's centre is never seen by DF: unknown, not free.
    i = vol.grid.index_of([[-0.05, 0.0, 0.0]])[0]
    assert state[tuple(i)] == UNKNOWN


# ----------------------------------------------------------------------------------------------------------------
# Persistence and meshes


def fused_sphere(n_views=4, vs=0.01, tau=0.03):
    vol = host_volume((-0.24, -0.24, -0.24), (0.24, 0.24, 0.24), vs, tau)
    for pose in syn.orbit_poses((0, 0, 0), 0.8, n_views, elevation_deg=20):
        fr = syn.render(K_MID, W_MID, H_MID, pose, [syn.Sphere((0, 0, 0), 0.15)])
        vol.integrate(fr.depth, K_MID, pose, thickness_m=fr.thickness)
    return vol


@pytest.mark.parametrize("suffix", [".npz", ".h5"])
def test_save_load_round_trip(tmp_path, suffix):
    vol = fused_sphere(2)
    path = tmp_path / f"vol{suffix}"
    vol.save(path)
    back = TSDFVolume.load(path)
    assert back.grid == vol.grid
    assert back.voxel_size == vol.voxel_size and back.truncation == vol.truncation
    np.testing.assert_allclose(back.bounds_max, vol.bounds_max)
    np.testing.assert_array_equal(back.tsdf, vol.tsdf)
    np.testing.assert_array_equal(back.weight, vol.weight)
    assert back.frames_integrated == 2
    # Fusing on after a reload gives what fusing on without it gives.
    pose = look_at((0.0, 0.0, 0.8), (0, 0, 0))
    fr = syn.render(K_MID, W_MID, H_MID, pose, [syn.Sphere((0, 0, 0), 0.15)])
    for v in (vol, back):
        v.integrate(fr.depth, K_MID, pose, thickness_m=fr.thickness)
    np.testing.assert_array_equal(back.tsdf, vol.tsdf)
    assert not list(tmp_path.glob("*.tmp*")), "temporary file left behind"


def test_load_rejects_foreign_files(tmp_path):
    bad = tmp_path / "x.npz"
    np.savez(bad, tsdf=np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="missing field"):
        TSDFVolume.load(bad)
    with pytest.raises(ValueError, match=r"\.npz, \.h5 or \.hdf5"):
        fused_sphere(1).save(tmp_path / "x.txt")


def test_mesh_near_the_sphere_surface_and_exports(tmp_path):
    vol = fused_sphere(6)
    mesh = vol.extract_mesh()
    assert len(mesh.faces) > 1000
    r = np.linalg.norm(mesh.vertices, axis=1)
    err = np.abs(r - 0.15)
    assert np.median(err) < 0.1 * vol.voxel_size and err.max() < 0.5 * vol.voxel_size
    for ext in ("ply", "obj"):
        out = tmp_path / f"sphere.{ext}"
        mesh.export(out)
        m2 = trimesh.load(out, force="mesh")
        assert len(m2.faces) == len(mesh.faces)


def test_surface_nets_closed_and_outward_on_an_analytic_sdf():
    n, R = 40, 12.3
    ijk = np.indices((n, n, n)).transpose(1, 2, 3, 0) - 19.6
    sdf = np.linalg.norm(ijk, axis=-1) - R
    v, f = surface_nets(sdf, None, 0.0)
    mesh = trimesh.Trimesh(v, f, process=True)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume == pytest.approx(4 / 3 * math.pi * R**3, rel=0.02)  # positive: normals point outwards
    assert np.abs(np.linalg.norm(v - 19.6, axis=1) - R).max() < 0.5


# ----------------------------------------------------------------------------------------------------------------
# Bad input


@COLUMN
@pytest.mark.parametrize("w, h", [(1, 1), (3, 2), (17, 5)])
def test_tiny_images(w, h):
    vol = column_volume(0.05)
    K = np.array([[30.0, 0.0, 0.0], [0.0, 30.0, 0.0], [0.0, 0.0, 1.0]])
    depth = np.full((h, w), 1.0, np.float32)
    vol.integrate(depth, K, np.eye(4), thickness_m=np.full((h, w), 0.3, np.float32))
    z = vol.grid.axis_centers(2)
    assert np.array_equal(vol.weight[0, 0] > 0, z <= 1.0 + 0.3 + 0.05)


def test_bad_inputs_fail_clearly():
    vol = host_volume((-0.2, -0.2, -0.2), (0.2, 0.2, 0.2), 0.02, 0.05)
    depth = np.full((H_SMALL, W_SMALL), 0.5, np.float32)
    pose = look_at((0, 0, 0.6), (0, 0, 0))
    with pytest.raises(ValueError, match="thickness_m: shape"):
        vol.integrate(depth, K_SMALL, pose, thickness_m=np.zeros((H_SMALL, W_SMALL + 1)))
    with pytest.raises(ValueError, match="mask: shape"):
        vol.integrate(depth, K_SMALL, pose, mask=np.ones((H_SMALL + 1, W_SMALL), bool))
    with pytest.raises(ValueError, match="depth_m: expected an"):
        vol.integrate(depth[None], K_SMALL, pose)
    nan = depth.copy()
    nan[3, 4] = np.nan
    with pytest.raises(ValueError, match="depth_m: 1 NaN"):
        vol.integrate(nan, K_SMALL, pose)
    with pytest.raises(ValueError, match="depth_m: .*negative"):
        vol.integrate(-depth, K_SMALL, pose)
    with pytest.raises(ValueError, match="thickness_m: .*negative"):
        vol.integrate(depth, K_SMALL, pose, thickness_m=-np.ones_like(depth))
    singular = pose.copy()
    singular[:3, 0] = 0
    with pytest.raises(CameraError, match="world_from_camera: rotation block is singular"):
        vol.integrate(depth, K_SMALL, singular)
    scaled = pose.copy()
    scaled[:3, :3] *= 2
    with pytest.raises(CameraError, match="world_from_camera: .*rigid"):
        vol.integrate(depth, K_SMALL, scaled)
    bad_K = K_SMALL.copy()
    bad_K[0, 0] = 0
    with pytest.raises(CameraError, match="K: focal lengths"):
        vol.integrate(depth, bad_K, pose)
    with pytest.raises(ValueError, match="weight"):
        vol.integrate(depth, K_SMALL, pose, weight=0)
    with pytest.raises(ValueError, match="rule"):
        vol.occupancy("nope")
    with pytest.raises(ValueError, match="bounds_min must be < bounds_max"):
        TSDFVolume((0, 0, 0), (1, 0, 1), 0.1, 0.3)
    with pytest.raises(ValueError, match="voxel_size"):
        TSDFVolume((0, 0, 0), (1, 1, 1), 0.0, 0.3)
    with pytest.raises(ValueError, match="truncation"):
        TSDFVolume((0, 0, 0), (1, 1, 1), 0.1, -1)
    with pytest.raises(ValueError, match="device"):
        TSDFVolume((0, 0, 0), (1, 1, 1), 0.1, 0.3, device="tpu")


def test_bounds_that_miss_the_object_warn():
    vol = host_volume((-0.2, -0.2, -0.2), (0.2, 0.2, 0.2), 0.02, 0.05)
    pose = look_at((1.5, 0.0, 0.0), (2.0, 0.0, 0.0))  # looking away from the volume at a sphere outside it
    fr = syn.render(K_SMALL, W_SMALL, H_SMALL, pose, [syn.Sphere((2.0, 0.0, 0.0), 0.2)])
    with pytest.warns(OutOfBoundsWarning, match="outside the volume bounds"):
        stats = vol.integrate(fr.depth, K_SMALL, pose, thickness_m=fr.thickness, mask=fr.instance == 1)
    assert stats.fraction_outside == 1.0 and stats.voxels_updated == 0
    inside = look_at((0.6, 0.0, 0.0), (0, 0, 0))
    fr = syn.render(K_SMALL, W_SMALL, H_SMALL, inside, [syn.Sphere((0, 0, 0), 0.1)])
    with warnings.catch_warnings():
        warnings.simplefilter("error", OutOfBoundsWarning)
        assert vol.integrate(fr.depth, K_SMALL, inside, mask=fr.instance == 1).fraction_outside == 0.0
    # Object-only fusion with a strict threshold: bounds that clip the object warn.
    strict = host_volume((-0.2, -0.2, -0.2), (0.2, 0.2, 0.02), 0.02, 0.05, warn_outside=0.02)
    fr = syn.render(K_SMALL, W_SMALL, H_SMALL, inside, [syn.Sphere((0, 0, 0), 0.15)])
    with pytest.warns(OutOfBoundsWarning):
        stats = strict.integrate(fr.depth, K_SMALL, inside, mask=fr.instance == 1)
    assert 0.1 < stats.fraction_outside < 0.9


# ----------------------------------------------------------------------------------------------------------------
# Metrics


def test_metrics_against_hand_counts():
    pred = np.array([[1, 1, 0, 0], [1, 0, 0, 1]], bool)
    gt = np.array([[1, 0, 1, 0], [1, 0, 1, 0]], bool)
    m = occupancy_metrics(pred, gt)  # TP 2, FP 2, FN 2, TN 2
    assert (m.tp, m.fp, m.fn, m.tn) == (2, 2, 2, 2)
    assert m.iou == pytest.approx(2 / 6) and m.precision == pytest.approx(0.5) and m.recall == pytest.approx(0.5)
    region = np.array([[1, 1, 1, 0], [0, 0, 0, 0]], bool)  # TP 1, FP 1, FN 1
    m = occupancy_metrics(pred, gt, region)
    assert (m.tp, m.fp, m.fn, m.tn) == (1, 1, 1, 0)
    assert m.iou == pytest.approx(1 / 3)
    empty = occupancy_metrics(np.zeros(3, bool), np.zeros(3, bool))
    assert math.isnan(empty.iou) and math.isnan(empty.precision) and math.isnan(empty.recall)
    only_fn = occupancy_metrics(np.zeros(3, bool), np.array([1, 0, 0], bool))
    assert only_fn.iou == 0 and math.isnan(only_fn.precision) and only_fn.recall == 0
    with pytest.raises(ValueError, match="shape"):
        occupancy_metrics(np.zeros(3, bool), np.zeros(4, bool))
    with pytest.raises(ValueError, match="bool"):
        occupancy_metrics(np.zeros(3), np.zeros(3, bool))


def test_fusion_evaluator_outputs(tmp_path, sphere_setup):
    import cv2

    R, vs, bmin, bmax, gt = sphere_setup
    ev = FusionEvaluator(VoxelGrid.from_bounds(bmin, bmax, vs), 2 * vs, gt, rule="paper")
    for i, pose in enumerate(syn.orbit_poses((0, 0, 0), 0.8, 4, elevation_deg=20)):
        fr = syn.render(K_MID, W_MID, H_MID, pose, [syn.Sphere((0, 0, 0), R)])
        row = ev.add_frame(fr.depth, K_MID, pose, fr.thickness, frame_id=f"{i:06d}")
        assert row["ours_iou"] > row["df_iou"]
    ev.to_csv(tmp_path / "m.csv")
    ev.to_json(tmp_path / "m.json")
    ev.plot(tmp_path / "m.png")
    rows = list(csv.DictReader(open(tmp_path / "m.csv")))
    assert len(rows) == 4 and rows[2]["frame_id"] == "000002" and float(rows[3]["ours_recall"]) > 0.95
    assert rows[0]["rule"] == "paper" and rows[0]["voxels"] == "all"
    doc = json.loads((tmp_path / "m.json").read_text())
    assert doc["settings"]["occupancy_rule"] == "paper" and "all voxels" in doc["settings"]["voxels"]
    assert doc["mean"]["ours"]["iou"] == pytest.approx(np.mean([float(r["ours_iou"]) for r in rows]))
    img = cv2.imread(str(tmp_path / "m.png"))
    assert img is not None and img.shape[1] == 900
    table = ev.markdown_table()
    lines = table.splitlines()
    assert lines[0] == "| Sequence | DF | Ours |" and lines[2].startswith("| IoU |")
    assert [ln.split("|")[1].strip() for ln in lines[2:5]] == ["IoU", "Precision", "Recall"]
    assert "Occupancy rule 'paper'" in table and "all voxels of the grid" in table and "mean over frames" in table


# ----------------------------------------------------------------------------------------------------------------
# Ground truth


def test_voxelisation_matches_trimesh_contains_and_the_analytic_solid():
    grid = VoxelGrid.from_bounds((-0.3, -0.3, -0.3), (0.3, 0.3, 0.3), 0.025)
    centres = grid.centers().reshape(-1, 3)
    sphere = trimesh.creation.icosphere(2, 0.2)
    occ = voxelize_mesh(sphere, grid)
    np.testing.assert_array_equal(occ, sphere.contains(centres).reshape(grid.shape))
    T = trimesh.transformations.random_rotation_matrix(np.random.default_rng(3).random(3))
    T[:3, 3] = (0.02, -0.01, 0.03)
    box = trimesh.creation.box((0.2, 0.3, 0.1))
    occ = voxelize_mesh(box, grid, T)
    local = (centres - T[:3, 3]) @ T[:3, :3]
    np.testing.assert_array_equal(occ.reshape(-1), np.all(np.abs(local) < (0.1, 0.15, 0.05), axis=1))
    # Centres exactly on horizontal faces: half-open along z, so the voxel count equals the volume.
    fine = VoxelGrid.from_bounds((-0.3, -0.3, -0.3), (0.3, 0.3, 0.3), 0.01)
    assert voxelize_mesh(trimesh.creation.box((0.2, 0.2, 0.2)), fine).sum() == 8000
    both = voxelize_meshes({"a": sphere, "b": box}, grid, {"b": T})
    assert np.array_equal(both, voxelize_mesh(sphere, grid) | occ)


def test_non_watertight_mesh_raises_naming_it():
    grid = VoxelGrid.from_bounds((-0.3, -0.3, -0.3), (0.3, 0.3, 0.3), 0.05)
    open_mesh = trimesh.creation.box((0.2, 0.2, 0.2))
    open_mesh.update_faces(np.arange(len(open_mesh.faces)) > 1)
    with pytest.raises(ValueError, match="'lid-less box'.*not watertight"):
        voxelize_meshes([trimesh.creation.icosphere(1, 0.1), open_mesh], grid, names=["ball", "lid-less box"])


def test_ycbv_convention():
    g = ycbv_grid()
    assert g.shape == (256, 256, 256)
    assert g.voxel_size == pytest.approx(1.5 / 256)
    np.testing.assert_allclose(g.bounds_min, (-0.75, -0.75, -0.3))
    np.testing.assert_allclose(g.bounds_max, (0.75, 0.75, 1.2))
    rt = look_at((0.3, -0.4, 0.9), (0, 0, 0.1))  # world_from_camera ...
    rt34 = np.linalg.inv(rt)[:3]  # ... and its (3, 4) world-to-camera, as in -meta.mat
    pose = np.eye(4)[:3]
    pose[:, 3] = (0.0, 0.0, 0.8)  # object 0.8 m in front of the camera
    np.testing.assert_allclose(ycbv_world_from_camera(rt34), rt, atol=1e-12)
    np.testing.assert_allclose(ycbv_world_from_object(rt34, pose), rt @ np.vstack([pose, [0, 0, 0, 1]]), atol=1e-12)
    small = VoxelGrid.from_bounds((-0.75, -0.75, -0.3), (0.75, 0.75, 1.2), 1.5 / 64)
    meta = {"cls_indexes": np.array([[2]]), "poses": pose, "rotation_translation_matrix": rt34}
    occ = ycbv_ground_truth(meta, {2: trimesh.creation.icosphere(2, 0.1)}, grid=small)
    centre = rt @ np.array([0, 0, 0.8, 1])
    idx = small.index_of(centre[None, :3])[0]
    assert occ[tuple(idx)] and 0 < occ.sum() < 400
    with pytest.raises(ValueError, match="no mesh for class index 2"):
        ycbv_ground_truth(meta, {1: trimesh.creation.icosphere(1, 0.1)}, grid=small)


def test_synthetic_sphere_thickness_is_the_planar_chord():
    K = np.array([[200.0, 0, 50.0], [0, 200.0, 40.0], [0, 0, 1]])
    fr = syn.render(K, 101, 81, np.eye(4), [syn.Sphere((0.0, 0.0, 1.0), 0.2)])
    assert fr.depth[40, 50] == pytest.approx(0.8, abs=1e-6) and fr.thickness[40, 50] == pytest.approx(0.4, abs=1e-6)
    assert fr.depth[0, 0] == 0 and fr.thickness[0, 0] == 0 and fr.instance[40, 50] == 1


# ----------------------------------------------------------------------------------------------------------------
# Against an established TSDF implementation


def test_df_agrees_with_open3d_uniform_tsdf_volume():
    o3d = require("open3d", "pip install -e '.[bench]' and the libusb-1.0-0 system package (scripts/system-deps.sh)")
    res, L, origin = 48, 0.72, np.array([-0.36, -0.36, -0.24])
    vs = L / res
    tau = 3 * vs
    ours = host_volume(origin, origin + L, vs, tau)
    # Open3D: voxel centres at origin + (i + 0.5) * voxel_length as ours; sdf_trunc in metres (it stores
    # sdf / sdf_trunc); depth_scale 1 for metres; extrinsic = camera_from_world; array index x * res^2 + y * res + z.
    o3v = o3d.pipelines.integration.UniformTSDFVolume(
        L, res, tau, o3d.pipelines.integration.TSDFVolumeColorType.NoColor, origin.reshape(3, 1))
    intr = o3d.camera.PinholeCameraIntrinsic(W_MID, H_MID, K_MID[0, 0], K_MID[1, 1], K_MID[0, 2], K_MID[1, 2])
    spheres = [syn.Sphere((0.05, -0.02, 0.02), 0.15)]
    planes = [syn.Plane((0, 0, -0.13), (0, 0, 1))]
    for pose in syn.orbit_poses((0, 0, 0), 0.9, 3, elevation_deg=35):
        fr = syn.render(K_MID, W_MID, H_MID, pose, spheres, planes=planes)
        ours.integrate(fr.depth, K_MID, pose)
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.zeros((H_MID, W_MID, 3), np.uint8)), o3d.geometry.Image(fr.depth),
            depth_scale=1.0, depth_trunc=100.0, convert_rgb_to_intensity=False)
        o3v.integrate(rgbd, intr, np.linalg.inv(pose))
    a = np.asarray(o3v.extract_volume_tsdf())
    o_t, o_w = a[:, 0].reshape(res, res, res), a[:, 1].reshape(res, res, res)
    # Open3D's band behind the surface is measured along the ray, ours along the optical axis (slightly wider).
    o_obs, our_obs = o_w > 0, ours.weight > 0
    assert o_obs.sum() > 5000
    assert (o_obs & our_obs).sum() / o_obs.sum() > 0.995
    both = o_obs & our_obs & (np.abs(o_t) > 0.05) & (np.abs(ours.tsdf) > 0.05)
    assert (np.sign(o_t[both]) == np.sign(ours.tsdf[both])).mean() > 0.995
    # Zero crossings along world-z columns (the plane and the sphere's top): within one voxel of each other.
    zc = ours.grid.axis_centers(2)

    def crossings(t, w):
        out = {}
        for i, j in np.argwhere(np.any(w > 0, axis=2)):
            col, ok = t[i, j], w[i, j] > 0
            s = np.flatnonzero(ok[:-1] & ok[1:] & ((col[:-1] < 0) != (col[1:] < 0)))
            if s.size == 1:
                k = s[0]
                out[(i, j)] = zc[k] + vs * col[k] / (col[k] - col[k + 1])
        return out

    co, cu = crossings(o_t, o_w), crossings(ours.tsdf, ours.weight)
    common = sorted(set(co) & set(cu))
    assert len(common) > 300
    diff = np.array([abs(co[k] - cu[k]) for k in common])
    assert np.quantile(diff, 0.99) < vs and np.median(diff) < 0.1 * vs
