"""Render core against analytic shapes and the trimesh ray-cast oracle (real Blender, Cycles on the CPU).

Camera: the YCB-Video intrinsics scaled to 160x120 (fx != fy, principal point off centre), so the Blender
camera mapping (lens, shift, pixel aspect) is exercised exactly as at full resolution.
"""

from __future__ import annotations

import gc
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy import ndimage

from xsection_toolkit.dataset_spec.camera import YCBV_K_0000_0059, look_at, project, scale_intrinsics, transform_points
from xsection_toolkit.dataset_spec.raycast import raycast
from xsection_toolkit.dataset_spec.scene import SceneError, load_scene, scene_from_dict

pytestmark = pytest.mark.blender

W, H = 160, 120
K = scale_intrinsics(np.array(YCBV_K_0000_0059), 0.25)
CAM = look_at([0.25, -0.35, 0.30], [0.0, 0.0, 0.02])


def pose(rot_deg=(0.0, 0.0, 0.0), t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = trimesh.transformations.euler_matrix(*np.radians(rot_deg))
    T[:3, 3] = t
    return T


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    d = tmp_path_factory.mktemp("meshes")
    shapes = {
        "sphere.ply": trimesh.creation.icosphere(subdivisions=5, radius=0.05),
        "box.obj": trimesh.creation.box(extents=(0.10, 0.06, 0.04)),
        "cylinder.stl": trimesh.creation.cylinder(radius=0.035, height=0.10, sections=128),
        "torus.ply": trimesh.creation.torus(major_radius=0.05, minor_radius=0.018, major_sections=96, minor_sections=48),
        "open.ply": trimesh.creation.cylinder(radius=0.03, height=0.08, sections=64),
        "small_sphere.ply": trimesh.creation.icosphere(subdivisions=5, radius=0.02),
    }
    open_mesh = shapes["open.ply"]
    open_mesh.update_faces(np.abs(open_mesh.face_normals[:, 2]) < 0.5)  # drop the caps: an open tube
    for name, mesh in shapes.items():
        mesh.export(d / name)
    return d


def scene_dict(objects, crop=None, samples=4):
    d = {"camera": {"K": K.tolist(), "width": W, "height": H, "world_from_camera": CAM.tolist()},
         "objects": [{"mesh": m, "world_from_object": T.tolist()} for m, T in objects],
         "lights": [{"type": "point", "position": [0.4, -0.4, 0.8], "intensity": 40.0}],
         "render": {"samples": samples, "seed": 1, "denoise": False}}
    if crop:
        d["render"]["crop"] = list(crop)
    return d


def oracle(meshes_dir, objects, crop=None):
    world = [trimesh.load(meshes_dir / m, force="mesh", process=False).apply_transform(T) for m, T in objects]
    return raycast(world, K, W, H, CAM, crop)


def interior(mask: np.ndarray) -> np.ndarray:
    return ndimage.binary_erosion(mask, iterations=2)


# Bounds at the measured precision, with a margin (|error| in metres). Measured with Cycles (bpy 5.0.1, CPU) on
# these scenes: against the ray-cast oracle, depth and thickness agree to float32 rounding (median <= 0.0001 mm,
# p99 <= 0.004 mm, the worst being the cylinder's grazing rim); against the analytic shapes the tessellation
# dominates (sphere thickness median 0.024 mm, p99 0.058 mm; cylinder p99 0.092 mm). Tight on purpose: a constant
# 0.1 mm thickness or depth bias, or thickness measured along the ray instead of as planar z, must fail.
ORACLE_TOL = {"median": 0.005e-3, "p99": 0.02e-3}
ANALYTIC_TOL = {"median": 0.04e-3, "p99": 0.15e-3}


def assert_close(name, got, want, where, tol):
    err = np.abs(got[where].astype(np.float64) - want[where])
    assert where.sum() > 50, f"{name}: too few interior pixels ({where.sum()}) to judge"
    med, p99 = np.median(err), np.percentile(err, 99)
    print(f"measured {name}: median {med * 1e3:.5f} mm, p99 {p99 * 1e3:.5f} mm, max {err.max() * 1e3:.5f} mm")
    assert med <= tol["median"] and p99 <= tol["p99"], \
        f"{name}: |error| median {med * 1e3:.5f} mm, p99 {p99 * 1e3:.5f} mm (bounds {tol['median'] * 1e3:.3f}, " \
        f"{tol['p99'] * 1e3:.3f} mm)"


def iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def camera_rays_world(crop=None):
    from xsection_toolkit.dataset_spec.camera import pixel_rays

    x0, y0, x1, y1 = crop or (0, 0, W, H)
    d = pixel_rays(K, W, H)[y0:y1, x0:x1] @ CAM[:3, :3].T
    return CAM[:3, 3], d  # d has camera-z = 1, so distances along d are planar depths


def analytic_sphere(center, radius):
    o, d = camera_rays_world()
    oc = o - np.asarray(center)
    a = np.einsum("...i,...i", d, d)
    b = 2 * np.einsum("...i,i", d, oc)
    c = oc @ oc - radius**2
    disc = b * b - 4 * a * c
    hit = disc > 0
    sq = np.sqrt(np.where(hit, disc, 0))
    z0, z1 = (-b - sq) / (2 * a), (-b + sq) / (2 * a)
    return np.where(hit, z0, 0), np.where(hit, z1 - z0, 0), hit


def analytic_box(T, extents):
    """Slab test in the box frame; d scaled so that parameters are planar depths."""
    o, d = camera_rays_world()
    inv = np.linalg.inv(T)
    ol = inv[:3, :3] @ o + inv[:3, 3]
    dl = d @ inv[:3, :3].T
    half = np.asarray(extents) / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - ol) / dl, (half - ol) / dl
    tmin = np.nanmax(np.minimum(t1, t2), axis=-1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
    hit = (tmax > tmin) & (tmin > 0)
    return np.where(hit, tmin, 0), np.where(hit, tmax - tmin, 0), hit


def analytic_cylinder(T, radius, height):
    """Finite z-axis cylinder in its frame: side quadratic plus the two caps."""
    o, d = camera_rays_world()
    inv = np.linalg.inv(T)
    ol = inv[:3, :3] @ o + inv[:3, 3]
    dl = d @ inv[:3, :3].T
    a = dl[..., 0] ** 2 + dl[..., 1] ** 2
    b = 2 * (ol[0] * dl[..., 0] + ol[1] * dl[..., 1])
    c = ol[0] ** 2 + ol[1] ** 2 - radius**2
    disc = b * b - 4 * a * c
    sq = np.sqrt(np.where(disc > 0, disc, 0))
    s0, s1 = (-b - sq) / (2 * a), (-b + sq) / (2 * a)
    with np.errstate(divide="ignore", invalid="ignore"):
        c0, c1 = (-height / 2 - ol[2]) / dl[..., 2], (height / 2 - ol[2]) / dl[..., 2]
    cmin, cmax = np.minimum(c0, c1), np.maximum(c0, c1)
    tmin, tmax = np.maximum(s0, cmin), np.minimum(s1, cmax)
    hit = (disc > 0) & (tmax > tmin) & (tmin > 0)
    return np.where(hit, tmin, 0), np.where(hit, tmax - tmin, 0), hit


SINGLE = {
    "sphere": ("sphere.ply", pose(t=(0.0, 0.0, 0.05)), lambda: analytic_sphere((0.0, 0.0, 0.05), 0.05)),
    "rotated_box": ("box.obj", pose((20, -35, 50), (0.0, 0.0, 0.03)),
                    lambda: analytic_box(pose((20, -35, 50), (0.0, 0.0, 0.03)), (0.10, 0.06, 0.04))),
    "cylinder": ("cylinder.stl", pose((70, 0, 30), (0.0, 0.0, 0.04)),
                 lambda: analytic_cylinder(pose((70, 0, 30), (0.0, 0.0, 0.04)), 0.035, 0.10)),
    "torus": ("torus.ply", pose((50, 10, 0), (0.0, 0.0, 0.03)), None),
}


@pytest.mark.parametrize("name", list(SINGLE))
def test_single_object_matches_oracle_and_analytic(renderer, meshes, name):
    mesh, T, analytic = SINGLE[name]
    scene = scene_from_dict(scene_dict([(mesh, T)]), meshes)
    res = renderer.render(scene)
    ref = oracle(meshes, [(mesh, T)])
    silhouette = res.instance == 1
    assert iou(silhouette, ref.instance == 1) >= 0.995
    inner = interior(silhouette) & (ref.instance == 1)
    assert_close(f"{name} depth vs ray-cast", res.depth, ref.depth, inner, ORACLE_TOL)
    assert_close(f"{name} thickness vs ray-cast", res.thickness, ref.thickness, inner, ORACLE_TOL)
    if analytic is not None:
        z, t, hit = analytic()
        assert iou(silhouette, hit) >= 0.99
        inner_a = inner & hit
        assert_close(f"{name} depth vs analytic", res.depth, z, inner_a, ANALYTIC_TOL)
        assert_close(f"{name} thickness vs analytic", res.thickness, t, inner_a, ANALYTIC_TOL)
    assert not res.warnings
    assert res.stats["objects"][0]["watertight"]
    # Off-object pixels carry nothing.
    assert np.all(res.depth[~silhouette] == 0) and np.all(res.thickness[~silhouette] == 0)


def at_pixel(u, v, depth):
    """World position of the point at planar ``depth`` (m) behind full-frame pixel centre (u, v)."""
    p = np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0]) * depth
    return tuple(CAM[:3, :3] @ p + CAM[:3, 3])


def test_objects_near_the_image_corners_have_planar_thickness(renderer, meshes):
    """Far off the optical axis the ray is ~4% longer than its planar depth, so thickness along the ray and
    planar z-thickness differ by about 1 mm on a 4 cm sphere: the bounds here tell them apart."""
    centres = [at_pixel(16, 14, 0.40), at_pixel(143, 105, 0.40)]
    objects = [("small_sphere.ply", pose(t=c)) for c in centres]
    res = renderer.render(scene_from_dict(scene_dict(objects), meshes))
    ref = oracle(meshes, objects)
    _, d = camera_rays_world()
    ray_over_planar = np.linalg.norm(d, axis=-1)
    for k, c in enumerate(centres, start=1):
        sil = res.instance == k
        assert iou(sil, ref.instance == k) >= 0.99, f"instance {k}"
        z, t, hit = analytic_sphere(c, 0.02)
        inner = interior(sil) & (ref.instance == k) & hit
        assert_close(f"corner {k} depth vs ray-cast", res.depth, ref.depth, inner, ORACLE_TOL)
        assert_close(f"corner {k} thickness vs ray-cast", res.thickness, ref.thickness, inner, ORACLE_TOL)
        assert_close(f"corner {k} depth vs analytic", res.depth, z, inner, ANALYTIC_TOL)
        assert_close(f"corner {k} thickness vs analytic", res.thickness, t, inner, ANALYTIC_TOL)
        # The scene discriminates: along-the-ray thickness would be off by far more than the bounds allow.
        gap = (ray_over_planar[inner] - 1) * t[inner]
        assert np.median(gap) > 0.5e-3, f"corner {k}: ray vs planar gap only {np.median(gap) * 1e3:.3f} mm"


def test_torus_thickness_is_first_wall_only(renderer, meshes):
    """A ray through both walls of the torus reports the first wall, not the span to the far wall."""
    T = pose((0, 0, 0), (0.0, 0.0, 0.0))
    scene = scene_from_dict(scene_dict([("torus.ply", T)]), meshes)
    res = renderer.render(scene)
    t = res.thickness[res.instance == 1]
    assert t.max() <= 2 * 0.018 / np.cos(np.radians(60)) + 1e-3  # bounded by one tube's chord
    assert t.max() > 0.02


def test_three_overlapping_objects(renderer, meshes):
    objects = [("sphere.ply", pose(t=(0.0, 0.0, 0.05))),
               ("box.obj", pose((0, 0, 30), (0.09, -0.02, 0.02))),
               ("cylinder.stl", pose((90, 0, 10), (-0.04, 0.11, 0.035)))]
    scene = scene_from_dict(scene_dict(objects), meshes)
    res = renderer.render(scene)
    ref = oracle(meshes, objects)
    for k in (1, 2, 3):
        assert iou(res.instance == k, ref.instance == k) >= 0.99, f"instance {k}"
        inner = interior(res.instance == k) & (ref.instance == k)
        assert_close(f"object {k} depth", res.depth, ref.depth, inner, ORACLE_TOL)
        assert_close(f"object {k} thickness", res.thickness, ref.thickness, inner, ORACLE_TOL)
    # They overlap in the image: each pair of silhouettes touches, so occlusion ordering was exercised.
    dil = {k: ndimage.binary_dilation(res.instance == k, iterations=2) for k in (1, 2, 3)}
    assert (dil[1] & (res.instance == 2)).any() and (dil[1] & (res.instance == 3)).any()
    fg = res.instance > 0
    assert iou(fg, ref.instance > 0) >= 0.995


def test_projected_vertices_land_on_the_silhouette(renderer, meshes):
    T = pose((10, 20, 30), (0.01, 0.02, 0.03))
    scene = scene_from_dict(scene_dict([("box.obj", T)]), meshes)
    res = renderer.render(scene)
    verts_cam = transform_points(np.linalg.inv(CAM) @ T, trimesh.load(meshes / "box.obj", force="mesh").vertices)
    uv = project(K, verts_cam)
    # A convex object's silhouette is the projected convex hull of its vertices: with pixel centres at
    # integers every pixel centre inside the hull (by more than a hair) is covered, none outside it is.
    import cv2

    hull = cv2.convexHull(uv.astype(np.float32))
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    dist = np.array([cv2.pointPolygonTest(hull, (float(a), float(b)), True) for a, b in zip(u.ravel(), v.ravel())])
    dist = dist.reshape(H, W)
    sil = res.instance == 1
    assert np.all(sil[dist > 0.02]), "pixel centres inside the projected hull are missing from the silhouette"
    assert not np.any(sil[dist < -0.02]), "silhouette pixels outside the projected hull"


def test_crop_region_matches_full_frame(renderer, meshes):
    objects = [("sphere.ply", pose(t=(0.0, 0.0, 0.05)))]
    full = renderer.render(scene_from_dict(scene_dict(objects), meshes))
    crop = (37, 21, 117, 81)
    part = renderer.render(scene_from_dict(scene_dict(objects, crop=crop), meshes))
    x0, y0, x1, y1 = crop
    assert part.depth.shape == (y1 - y0, x1 - x0)
    np.testing.assert_allclose(part.depth, full.depth[y0:y1, x0:x1], atol=1e-6)
    np.testing.assert_allclose(part.thickness, full.thickness[y0:y1, x0:x1], atol=1e-6)
    np.testing.assert_array_equal(part.instance, full.instance[y0:y1, x0:x1])
    np.testing.assert_array_equal(part.full_frame()["instance"][y0:y1, x0:x1], part.instance)


def test_rgb_is_lit_straight_alpha_and_covers_the_silhouette(renderer, meshes):
    scene = scene_from_dict(scene_dict([("sphere.ply", pose(t=(0.0, 0.0, 0.05)))], samples=8), meshes)
    res = renderer.render(scene)
    assert res.rgb.dtype == np.uint8 and res.rgb.shape == (H, W, 3)
    inner = interior(res.instance == 1)
    assert np.all(res.alpha[inner] > 0.99)
    assert np.all(res.alpha[~ndimage.binary_dilation(res.instance == 1, iterations=2)] < 0.01)
    assert res.rgb[inner].mean() > 40  # lit, not black
    # Straight alpha: edge pixels are not darkened towards black relative to the interior.
    # A lit sphere's rim, antialiased by the pixel filter, surely has partly covered pixels: the check always runs.
    edge = (res.alpha > 0.2) & (res.alpha < 0.8)
    assert edge.sum() > 20, f"only {edge.sum()} partly covered pixels on the sphere's rim"
    ring = ndimage.binary_dilation(edge, iterations=2) & (res.alpha > 0.99)  # fully covered pixels next to the rim
    ratio = res.rgb[edge].mean() / res.rgb[ring].mean()
    # Measured 0.85 over 112 rim pixels; premultiplied colour would darken the rim by about alpha ** (1 / 2.4).
    assert ratio > 0.5 * res.rgb[inner].mean() / res.rgb[ring].mean() and ratio > 0.75, ratio


def test_rgb_on_a_crop_grid_is_the_frame_image_at_crop_resolution(renderer, meshes):
    """``rgb_camera`` renders the RGB pass on a crop's own pixels: the same object at the crop mask's place,
    coloured as the frame render resampled into the crop; the data passes stay on the frame's grid."""
    import dataclasses

    from xsection_toolkit.dataset_spec import crop
    from xsection_toolkit.dataset_spec.camera import PinholeCamera

    scene = scene_from_dict(scene_dict([("sphere.ply", pose(t=(0.0, 0.0, 0.05)))], samples=16), meshes)
    scene = dataclasses.replace(scene, render=dataclasses.replace(scene.render, denoise=True))
    frame = renderer.render(scene)
    box = crop.crop_box_4x3(frame.instance == 1)
    size = (32, 24)  # the sphere's box is about 2x that: the grid is coarser than the frame's
    assert box[2] - box[0] > 1.5 * size[0]
    Kg, grid_size, (a0, b0, a1, b1) = crop.crop_grid_camera(K, W, H, box, size)
    on_grid = dataclasses.replace(scene, render=dataclasses.replace(
        scene.render, rgb_camera=PinholeCamera(Kg, *grid_size), rgb_crop=(a0, b0, a1, b1)))
    res = renderer.render(on_grid)
    assert res.rgb.shape == (24, 32, 3) and res.alpha.shape == (24, 32)
    assert res.rgb_crop == (a0, b0, a1, b1) and res.rgb_size == grid_size
    np.testing.assert_array_equal(res.instance, frame.instance)  # data passes: the scene camera's frame
    assert res.full_frame()["rgb"].shape == (grid_size[1], grid_size[0], 3)
    mask = crop.crop_mask_of(frame.instance == 1, box, size) > 0
    assert iou(res.alpha > 0.5, mask) > 0.95
    want = crop.crop_and_resize(frame.rgb, box, size, "linear")
    inner = ndimage.binary_erosion(mask, iterations=2)
    assert inner.sum() > 100
    diff = np.abs(res.rgb[inner].astype(float) - want[inner].astype(float))
    # Measured 0.33 (mean) on this sphere (IoU 0.99); the grid one crop pixel off gives 6.2 (IoU 0.90).
    assert diff.mean() < 2.0, diff.mean()
    with pytest.raises(SceneError, match=r"render\.rgb_crop"):
        renderer.render(dataclasses.replace(on_grid, render=dataclasses.replace(
            on_grid.render, rgb_crop=(0, 0, grid_size[0] + 1, 10))))


def test_open_mesh_is_reported_not_watertight(renderer, meshes):
    scene = scene_from_dict(scene_dict([("open.ply", pose((80, 0, 0), (0, 0, 0.04)))]), meshes)
    res = renderer.render(scene)
    assert res.stats["objects"][0]["watertight"] is False
    assert any("not watertight" in w and "objects[0]" in w for w in res.warnings)


def test_camera_inside_object_is_an_error(renderer, meshes):
    big = pose(t=tuple(CAM[:3, 3]))
    scene = scene_from_dict(scene_dict([("sphere.ply", big)]), meshes)
    with pytest.raises(SceneError, match="camera is inside objects\\[0\\]"):
        renderer.render(scene)


def test_many_views_do_not_grow_the_session(renderer, meshes):
    import bpy

    objects = [("sphere.ply", pose(t=(0.0, 0.0, 0.05))), ("box.obj", pose((0, 0, 30), (0.09, -0.02, 0.02)))]
    renderer.render(scene_from_dict(scene_dict(objects, crop=(40, 30, 80, 60)), meshes), passes=("depth",))
    counts = None
    for i in range(20):
        T = pose((0, 0, 10 * i), (0.0, 0.0, 0.05))
        renderer.render(scene_from_dict(scene_dict([("sphere.ply", T), objects[1]], crop=(40, 30, 80, 60)), meshes),
                        passes=("depth",))
        now = (len(bpy.data.objects), len(bpy.data.meshes), len(bpy.data.lights), len(bpy.data.materials),
               len(bpy.data.images))
        counts = counts or now
        assert now == counts, f"datablocks grew from {counts} to {now} at view {i}"
    gc.collect()


def _depth_only(K, size, objects, source):
    from xsection_toolkit.dataset_spec.camera import PinholeCamera
    from xsection_toolkit.dataset_spec.scene import ObjectSpec, RenderSettings, Scene

    return Scene(PinholeCamera(K, *size), np.eye(4), [ObjectSpec(p, T, p.stem) for p, T in objects], [],
                 RenderSettings(samples=1, denoise=False, passes=("depth", "instance")), source=source)


def test_a_mesh_file_rewritten_in_place_is_reloaded(renderer, tmp_path):
    """A long session (a notebook, the YCB-Video fixture writer) may rewrite a mesh file between views."""
    K = np.array([[80.0, 0, 31.5], [0, 80.0, 23.5], [0, 0, 1]])
    path = tmp_path / "box.ply"
    for size in (0.05, 0.1):
        box = trimesh.creation.box((size,) * 3)
        box.apply_translation((0, 0, 0.5))
        box.export(path)
        depth = renderer.render(_depth_only(K, (64, 48), [(path, np.eye(4))], "rewrite")).depth
        want = raycast([box], K, 64, 48, np.eye(4), thickness=False).depth
        assert np.abs(depth - want).max() < 1e-4, f"box of {size} m rendered as the file's previous content"


@pytest.mark.parametrize("failure", ["cancelled", "no file"])
def test_a_render_that_writes_no_image_raises_instead_of_returning_the_previous_view(renderer, tmp_path,
                                                                                      monkeypatch, failure):
    """Each pass is read back from the same file name: a cancelled render or a failed write would leave the
    previous view's file there, same size, and it would be returned as this view's image."""
    from xsection_toolkit.blender_addon import renderer as render_core

    K = np.array([[80.0, 0, 31.5], [0, 80.0, 23.5], [0, 0, 1]])
    path = tmp_path / "box.ply"
    box = trimesh.creation.box((0.05,) * 3)
    box.apply_translation((0, 0, 0.5))
    box.export(path)
    first = renderer.render(_depth_only(K, (64, 48), [(path, np.eye(4))], "first")).depth
    assert (first > 0).sum() > 50
    moved = np.eye(4)
    moved[0, 3] = 0.1
    real = render_core._render_still
    monkeypatch.setattr(render_core, "_render_still",
                        (lambda: {"CANCELLED"}) if failure == "cancelled" else (lambda: (real(), _unlink_output())[0]))
    with pytest.raises(render_core.RenderError, match="'moved'|moved: the data render"):
        renderer.render(_depth_only(K, (64, 48), [(path, moved)], "moved"))
    monkeypatch.undo()
    again = renderer.render(_depth_only(K, (64, 48), [(path, moved)], "moved")).depth
    want = raycast([box.copy().apply_transform(moved)], K, 64, 48, np.eye(4), thickness=False).depth
    assert np.abs(again - want).max() < 1e-4


def _unlink_output():
    """What a failed image write looks like from outside: the render finished, its file is not there."""
    import bpy

    Path(bpy.context.scene.render.filepath).unlink(missing_ok=True)


def test_mesh_cache_eviction_and_reuse_match_the_oracle(renderer, tmp_path, monkeypatch):
    """Meshes evicted, reloaded, swapped between object slots and shown twice in one view: every view must show
    exactly its own geometry (Cycles' persistent data must never keep a freed mesh's geometry)."""
    from xsection_toolkit.blender_addon import renderer as render_core

    monkeypatch.setattr(render_core, "MAX_CACHED_MESHES", 4)
    K = np.array([[70.0, 0, 31.5], [0, 70.0, 23.5], [0, 0, 1]])
    rng = np.random.default_rng(7)
    shapes = [trimesh.creation.box(rng.uniform(0.03, 0.08, 3)) for _ in range(3)]
    shapes += [trimesh.creation.icosphere(2, r) for r in (0.025, 0.035, 0.045)]
    paths = []
    for i, m in enumerate(shapes):
        paths.append(tmp_path / f"shape{i}.ply")
        m.export(paths[-1])
    for view in range(12):
        picks = rng.choice(len(shapes), size=3, replace=view % 4 == 0)  # every 4th view shows a mesh twice
        objects, world = [], []
        for k, j in enumerate(picks):
            T = pose(tuple(rng.uniform(0, 90, 3)), (-0.09 + 0.09 * k, rng.uniform(-0.03, 0.03), 0.45))
            objects.append((paths[j], T))
            world.append(shapes[j].copy().apply_transform(T))
        got = renderer.render(_depth_only(K, (64, 48), objects, f"view {view}"))
        want = raycast(world, K, 64, 48, np.eye(4))
        wrong = (np.abs(got.depth - want.depth) > 1e-3) | (got.instance != want.instance)
        assert wrong.sum() <= 3, f"view {view} ({picks}): {wrong.sum()} px differ from the oracle"


@pytest.mark.parametrize("mutate, match", [
    (lambda d: d["objects"][0].update(mesh="missing.obj"), r"objects\[0\]\.mesh'.*not found"),
    (lambda d: d["camera"].update(K=[[0, 0, 80], [0, 100, 60], [0, 0, 1]]), r"camera.*focal lengths must be positive"),
    (lambda d: d["camera"].update(width=0), r"camera\.width"),
    (lambda d: d["objects"][0].update(world_from_object=[[0] * 4] * 3 + [[0, 0, 0, 1]]), r"objects\[0\]\.world_from_object'.*singular"),
    (lambda d: d.pop("camera"), r"'<root>'.*'camera' is a required property"),
    (lambda d: d["render"].update(crop=[0, 0, 999, 10]), r"render\.crop"),
])
def test_bad_scenes_name_the_field(meshes, mutate, match):
    d = scene_dict([("sphere.ply", np.eye(4))])
    mutate(d)
    with pytest.raises(SceneError, match=match):
        scene_from_dict(d, meshes, "scene.json")


def test_invalid_json_and_unreadable_mesh(renderer, meshes, tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"camera": ')
    with pytest.raises(SceneError, match=r"bad.json: invalid JSON at line 1"):
        load_scene(bad)
    junk = tmp_path / "junk.obj"
    junk.write_bytes(b"\x00\x01 not a mesh")
    d = scene_dict([(str(junk), np.eye(4))])
    scene_path = tmp_path / "scene.json"
    scene_path.write_text(json.dumps(d))
    with pytest.raises(SceneError, match=r"objects\[0\]\.mesh'.*junk.obj"):
        renderer.render(load_scene(scene_path))


def test_render_scene_command_writes_arrays_and_previews_or_nothing(meshes, tmp_path):
    import subprocess
    import sys

    good = tmp_path / "scene.json"
    good.write_text(json.dumps(scene_dict([(str(meshes / "sphere.ply"), pose(t=(0.0, 0.0, 0.05)))], crop=(40, 30, 120, 90))))
    out = tmp_path / "out.h5"
    r = subprocess.run([sys.executable, "-m", "xsection_toolkit.cli", "render-scene", str(good), "--out", str(out),
                        "--previews", str(tmp_path / "prev"), "--full-frame"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    import h5py

    with h5py.File(out) as h5:
        assert {"rgb", "depth", "instance", "thickness", "alpha", "K", "world_from_camera", "crop"} <= set(h5)
        assert h5["depth"].shape == (H, W) and h5["rgb"].dtype == np.uint8
        assert h5["instance"][()].max() == 1
    assert {p.name for p in (tmp_path / "prev").iterdir()} == {f"out_{k}.png" for k in ("rgb", "depth", "thickness", "instance")}
    bad = tmp_path / "bad.json"
    d = scene_dict([(str(meshes / "sphere.ply"), pose(t=tuple(CAM[:3, 3])))])  # camera inside the sphere
    bad.write_text(json.dumps(d))
    out2 = tmp_path / "never.npz"
    r = subprocess.run([sys.executable, "-m", "xsection_toolkit.cli", "render-scene", str(bad), "--out", str(out2)],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "camera is inside objects[0]" in r.stderr and "bad.json" in r.stderr
    assert not out2.exists() and not list(tmp_path.glob("never*"))
