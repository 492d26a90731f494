"""Amodal masks and multi-layer thickness from the all-hits data render (real Blender, Cycles on the CPU).

References: rendering each object alone, the trimesh ray-cast oracle (first hits per object, every interval
along the ray) and analytic shapes (a thick-walled tube seen from the side, a sphere behind a sphere). The
camera is the YCB-Video intrinsics scaled to 128x96 (fx != fy), so the multilayer EXR is written with a pixel
aspect other than 1, as at full resolution.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from scipy import ndimage

from xsection_toolkit.dataset_spec.camera import YCBV_K_0000_0059, look_at, pixel_rays, scale_intrinsics
from xsection_toolkit.dataset_spec.raycast import raycast, raycast_intervals
from xsection_toolkit.dataset_spec.scene import SceneError, scene_from_dict

pytestmark = pytest.mark.blender

W, H = 128, 96
K = scale_intrinsics(np.array(YCBV_K_0000_0059), 0.2)
CAM = look_at([0.25, -0.35, 0.30], [0.0, 0.0, 0.02])
BASIC = ("depth", "instance", "thickness")
TUBE = (0.025, 0.04, 0.08)  # inner radius, outer radius, height (m) of the thick-walled tube


def pose(rot_deg=(0.0, 0.0, 0.0), t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = trimesh.transformations.euler_matrix(*np.radians(rot_deg))
    T[:3, 3] = t
    return T


def along_view(f: float, target=(0.0, 0.0, 0.02)) -> tuple:
    """The world point a fraction ``f`` of the way from ``target`` to the camera centre."""
    return tuple((1 - f) * np.asarray(target) + f * CAM[:3, 3])


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    d = tmp_path_factory.mktemp("layer_meshes")
    tube = trimesh.creation.annulus(r_min=TUBE[0], r_max=TUBE[1], height=TUBE[2], sections=256)
    from xsection_toolkit.pipelines.procedural import mug

    shapes = {
        "sphere.ply": trimesh.creation.icosphere(subdivisions=5, radius=0.05),
        "small_sphere.ply": trimesh.creation.icosphere(subdivisions=5, radius=0.025),
        "box.obj": trimesh.creation.box(extents=(0.10, 0.06, 0.04)),
        "cylinder.stl": trimesh.creation.cylinder(radius=0.03, height=0.10, sections=128),
        "tube.ply": tube,
        "mug.ply": mug().trimesh(),
    }
    for name, mesh in shapes.items():
        assert mesh.is_watertight, name
        mesh.export(d / name)
    return d


def scene_dict(objects, passes=None, layers=None, crop=None):
    d = {"camera": {"K": K.tolist(), "width": W, "height": H, "world_from_camera": CAM.tolist()},
         "objects": [{"mesh": str(m), "world_from_object": T.tolist()} for m, T in objects],
         "render": {"samples": 1, "seed": 1, "denoise": False, "passes": list(passes or BASIC)}}
    if layers is not None:
        d["render"]["layers"] = layers
    if crop:
        d["render"]["crop"] = list(crop)
    return d


def render(renderer, meshes, objects, **kw):
    return renderer.render(scene_from_dict(scene_dict(objects, **kw), meshes, source="layers-test"))


def world_meshes(meshes, objects):
    return [trimesh.load(meshes / m, force="mesh", process=False).apply_transform(T) for m, T in objects]


def iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


def boundary(mask: np.ndarray) -> np.ndarray:
    """Pixels within one pixel of the edge of ``mask``, where a pixel-centre ray may graze a tessellated edge."""
    return ndimage.binary_dilation(mask, iterations=1) & ~ndimage.binary_erosion(mask, iterations=1)


# An occluded scene: a small sphere in front of the box hides part of it; the box hides part of the cylinder.
CLUTTER = [("box.obj", pose((0, 0, 25), (0.0, 0.0, 0.02))),
           ("small_sphere.ply", pose(t=along_view(0.45, (0.015, -0.01, 0.03)))),
           ("cylinder.stl", pose((90, 0, 0), (-0.03, 0.09, 0.04)))]


# -- amodal masks ------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def cluttered(renderer, meshes):
    return render(renderer, meshes, CLUTTER, passes=(*BASIC, "amodal"))


def test_amodal_shape_dtype_and_visible_inside_amodal(cluttered):
    res = cluttered
    assert res.amodal.shape == (len(CLUTTER), H, W) and res.amodal.dtype == np.uint8
    assert set(np.unique(res.amodal)) <= {0, 1}
    for i in range(len(CLUTTER)):
        visible = res.instance == i + 1
        assert visible.sum() > 100, f"object {i} barely visible: the scene does not test it"
        assert np.all(res.amodal[i][visible] == 1), f"object {i}: visible pixels outside its amodal mask"
    # The scene occludes: the box and the cylinder each lose a sizeable part of their silhouettes.
    for i in (0, 2):
        hidden = (res.amodal[i] == 1) & (res.instance != i + 1)
        assert hidden.sum() > 50, f"object {i}: only {hidden.sum()} occluded pixels"


def test_amodal_equals_each_object_rendered_alone(renderer, meshes, cluttered):
    for i, obj in enumerate(CLUTTER):
        alone = render(renderer, meshes, [obj], passes=("instance",))
        np.testing.assert_array_equal(cluttered.amodal[i], (alone.instance == 1).astype(np.uint8),
                                      err_msg=f"object {i}: amodal mask differs from the object rendered alone")


def test_amodal_matches_the_ray_cast_oracle(meshes, cluttered):
    for i, mesh in enumerate(world_meshes(meshes, CLUTTER)):
        ref = raycast([mesh], K, W, H, CAM, thickness=False).instance > 0
        got = cluttered.amodal[i] == 1
        assert iou(got, ref) >= 0.99, f"object {i}: IoU {iou(got, ref):.4f}"
        assert not np.any((got != ref) & ~boundary(ref)), f"object {i}: amodal differs off the silhouette edge"


def test_all_hits_route_keeps_depth_instance_thickness(renderer, meshes, cluttered):
    """Asking for amodal switches the data shader; the first-layer outputs must not change at all."""
    plain = render(renderer, meshes, CLUTTER)
    assert plain.amodal is None and plain.layers is None
    for name in BASIC:
        np.testing.assert_array_equal(getattr(cluttered, name), getattr(plain, name), err_msg=name)
    assert cluttered.stats["objects"] == plain.stats["objects"]


def test_amodal_of_a_crop_and_full_frame(renderer, meshes, cluttered):
    crop = (30, 20, 100, 80)
    res = render(renderer, meshes, CLUTTER, passes=("amodal",), crop=crop)
    assert res.amodal.shape == (len(CLUTTER), 60, 70)
    assert res.depth is None and res.instance is None
    np.testing.assert_array_equal(res.amodal, cluttered.amodal[:, 20:80, 30:100])
    full = res.full_frame()["amodal"]
    assert full.shape == (len(CLUTTER), H, W) and full[:, :20].max() == 0
    np.testing.assert_array_equal(full[:, 20:80, 30:100], res.amodal)


def test_render_scene_command_writes_amodal_and_layers(meshes, tmp_path):
    import subprocess
    import sys

    import h5py

    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps(scene_dict([(meshes / m, T) for m, T in CLUTTER], passes=("depth", "instance", "amodal"))))
    out = tmp_path / "out.h5"
    r = subprocess.run([sys.executable, "-m", "xsection_toolkit.cli", "render-scene", str(scene), "--out", str(out),
                        "--layers", "2", "--threads", "1"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    with h5py.File(out) as h5:
        assert h5["amodal"].shape == (len(CLUTTER), H, W) and h5["amodal"].dtype == np.uint8
        assert h5["layers"].shape == (H, W, 2, 2) and h5["layers"].dtype == np.float32
        np.testing.assert_array_equal(h5["layers"][..., 0, 0], h5["depth"][()])
        assert "thickness" not in h5
    r = subprocess.run([sys.executable, "-m", "xsection_toolkit.cli", "render-scene", str(scene), "--out",
                        str(tmp_path / "never.npz"), "--layers", "0"], capture_output=True, text=True)
    assert r.returncode == 2 and "--layers 0" in r.stderr and not list(tmp_path.glob("never*"))


@pytest.mark.parametrize("value, match", [(0, "less than the minimum of 1"), (1.5, "not of type 'integer'"),
                                          (True, "not of type 'integer'"), ("2", "not of type 'integer'")])
def test_bad_layers_value_names_the_file_and_field(meshes, tmp_path, value, match):
    from xsection_toolkit.dataset_spec.scene import load_scene

    path = tmp_path / "scene.json"
    path.write_text(json.dumps(scene_dict(CLUTTER, layers=value)))
    with pytest.raises(SceneError, match=rf"scene.json: field 'render.layers': .*{match}"):
        load_scene(path)


def test_bad_layers_set_in_code_is_refused(renderer, meshes):
    scene = scene_from_dict(scene_dict(CLUTTER[:1]), meshes, source="coded")
    scene.render.layers = 0
    with pytest.raises(SceneError, match=r"coded: field 'render.layers': 0 is not an integer >= 1"):
        renderer.render(scene)


# -- multi-layer thickness ---------------------------------------------------------------------------

# Bounds at the measured precision, with a margin (|error| in metres), as in test_render_core: against the
# ray-cast oracle the intervals agree to float32 rounding, against analytic shapes the tessellation dominates.
# Measured (bpy 5.0.1, CPU) on these scenes: see the "measured" lines each test prints.
ORACLE_TOL = {"median": 0.005e-3, "p99": 0.02e-3}
ANALYTIC_TOL = {"median": 0.04e-3, "p99": 0.15e-3}


def camera_rays_world():
    d = pixel_rays(K, W, H) @ CAM[:3, :3].T
    return CAM[:3, 3], d  # d has camera-z = 1, so ray parameters are planar depths


def assert_close(name, got, want, where, tol):
    err = np.abs(got[where].astype(np.float64) - want[where])
    assert where.sum() > 50, f"{name}: too few pixels ({where.sum()}) to judge"
    med, p99 = np.median(err), np.percentile(err, 99)
    print(f"measured {name}: median {med * 1e3:.5f} mm, p99 {p99 * 1e3:.5f} mm, max {err.max() * 1e3:.5f} mm")
    assert med <= tol["median"] and p99 <= tol["p99"], \
        f"{name}: |error| median {med * 1e3:.5f} mm, p99 {p99 * 1e3:.5f} mm (bounds {tol['median'] * 1e3:.3f}, " \
        f"{tol['p99'] * 1e3:.3f} mm)"


def sphere_interval(center, radius):
    """(z_entry, z_exit, hit) (H, W) of each pixel ray through a sphere, planar z."""
    o, d = camera_rays_world()
    oc = o - np.asarray(center)
    a, b, c = np.einsum("...i,...i", d, d), 2 * np.einsum("...i,i", d, oc), oc @ oc - radius**2
    disc = b * b - 4 * a * c
    sq = np.sqrt(np.maximum(disc, 0))
    return (-b - sq) / (2 * a), (-b + sq) / (2 * a), disc > 0


def tube_intervals(T):
    """(H, W, 2, 2) analytic solid intervals of the thick-walled tube TUBE posed at T (axis = its local z)."""
    r_in, r_out, height = TUBE
    o, d = camera_rays_world()
    inv = np.linalg.inv(T)
    ol, dl = inv[:3, :3] @ o + inv[:3, 3], d @ inv[:3, :3].T

    def radial(r):
        a = dl[..., 0] ** 2 + dl[..., 1] ** 2
        b = 2 * (ol[0] * dl[..., 0] + ol[1] * dl[..., 1])
        disc = b * b - 4 * a * (ol[0] ** 2 + ol[1] ** 2 - r**2)
        sq = np.sqrt(np.maximum(disc, 0))
        return (-b - sq) / (2 * a), (-b + sq) / (2 * a), disc > 0

    c0, c1 = (-height / 2 - ol[2]) / dl[..., 2], (height / 2 - ol[2]) / dl[..., 2]
    cmin, cmax = np.minimum(c0, c1), np.maximum(c0, c1)
    s0, s1, hit_out = radial(r_out)
    a0, a1 = np.maximum(s0, cmin), np.minimum(s1, cmax)
    solid = hit_out & (a1 > a0)
    b0, b1, hit_in = radial(r_in)  # the hole runs the whole height: subtract the inner cylinder
    hole = hit_in & (b0 > a0) & (b1 < a1)
    out = np.zeros((H, W, 2, 2))
    out[solid & ~hole, 0] = np.stack([a0, a1], -1)[solid & ~hole]
    out[hole, 0] = np.stack([a0, b0], -1)[hole]
    out[hole, 1] = np.stack([b1, a1], -1)[hole]
    return out


def side_on_tube_pose():
    """The tube centred at (0, 0, 0.02) with its axis across the view direction: seen from the side."""
    view = np.array([0.0, 0.0, 0.02]) - CAM[:3, 3]
    axis = np.cross(view, [0.0, 0.0, 1.0])
    T = trimesh.geometry.align_vectors([0.0, 0.0, 1.0], axis / np.linalg.norm(axis))
    T[:3, 3] = (0.0, 0.0, 0.02)
    return T


def interior(mask):
    return ndimage.binary_erosion(mask, iterations=2)


def test_tube_seen_from_the_side_has_two_intervals(renderer, meshes):
    T = side_on_tube_pose()
    res = render(renderer, meshes, [("tube.ply", T)], passes=(*BASIC, "layers"), layers=2)
    assert res.layers.shape == (H, W, 2, 2) and res.layers.dtype == np.float32
    want = tube_intervals(T)
    two = want[..., 1, 0] > 0
    assert two.sum() > 300, "too few rays through the hollow to test the second interval"
    got_two = res.layers[..., 1, 0] > 0
    assert iou(got_two, two) >= 0.97, f"two-interval region IoU {iou(got_two, two):.4f}"
    inner = interior(two) & got_two
    for k, end in ((0, 0), (0, 1), (1, 0), (1, 1)):
        assert_close(f"tube layer {k} {'entry' if end == 0 else 'exit'} vs analytic", res.layers[..., k, end],
                     want[..., k, end], inner, ANALYTIC_TOL)
    one = interior((want[..., 0, 0] > 0) & ~two)
    assert_close("tube single-wall exit vs analytic", res.layers[..., 0, 1], want[..., 0, 1], one, ANALYTIC_TOL)
    assert np.all(res.layers[one, 1] == 0)
    # Layer 0 is today's depth and depth + thickness (the tube is one object, its first exit is its own).
    np.testing.assert_array_equal(res.layers[..., 0, 0], res.depth)
    np.testing.assert_allclose(res.layers[..., 0, 1], res.depth + res.thickness, atol=1e-6)


def test_sphere_behind_sphere_gives_one_interval_each(renderer, meshes):
    front_c, back_c = along_view(0.4, (0.03, 0.02, 0.02)), (0.0, 0.0, 0.02)
    objects = [("small_sphere.ply", pose(t=front_c)), ("sphere.ply", pose(t=back_c))]
    res = render(renderer, meshes, objects, passes=(*BASIC, "layers", "amodal"), layers=3)
    f0, f1, fhit = sphere_interval(front_c, 0.025)
    b0, b1, bhit = sphere_interval(back_c, 0.05)
    both = interior(fhit) & interior(bhit)
    assert np.all(res.instance[both] == 1) and np.all(res.amodal[1][both] == 1)
    assert_close("front sphere entry", res.layers[..., 0, 0], f0, both, ANALYTIC_TOL)
    assert_close("front sphere exit", res.layers[..., 0, 1], f1, both, ANALYTIC_TOL)
    assert_close("back sphere entry", res.layers[..., 1, 0], b0, both, ANALYTIC_TOL)
    assert_close("back sphere exit", res.layers[..., 1, 1], b1, both, ANALYTIC_TOL)
    assert np.all(res.layers[..., 2, :] == 0), "a third interval where there are two spheres only"
    only_back = interior(bhit & ~ndimage.binary_dilation(fhit, iterations=2))
    assert_close("back sphere alone entry", res.layers[..., 0, 0], b0, only_back, ANALYTIC_TOL)
    assert np.all(res.layers[only_back, 1:] == 0)
    assert np.all(res.layers[res.instance == 0] == 0), "intervals where the ray meets nothing"
    np.testing.assert_array_equal(res.layers[..., 0, 0], res.depth)
    np.testing.assert_allclose(res.layers[..., 0, 1], res.depth + res.thickness, atol=1e-6)


MUG = ("mug.ply", pose((0, 0, 200), (0.0, 0.0, 0.0)))


def test_mug_layers_match_the_ray_cast_oracle(renderer, meshes):
    """The procedural mug is a non-convex closed solid: walls, the hollow, the handle give several intervals."""
    L = 3
    res = render(renderer, meshes, [MUG], passes=(*BASIC, "layers"), layers=L)
    ref = raycast_intervals(world_meshes(meshes, [MUG]), K, W, H, CAM, L)
    for k in range(L):
        got_k, ref_k = res.layers[..., k, 0] > 0, ref[..., k, 0] > 0
        if k < 2:
            assert ref_k.sum() > 300, f"interval {k}: only {ref_k.sum()} oracle pixels"
        # Rays that graze a wall edge may split or join an interval; they are a thin band along edges.
        assert (got_k != ref_k).sum() <= max(0.03 * ref_k.sum(), 10), f"interval {k}: presence differs"
        where = got_k & ref_k
        if where.sum() > 50:
            for end, label in ((0, "entry"), (1, "exit")):
                assert_close(f"mug interval {k} {label} vs ray-cast", res.layers[..., k, end], ref[..., k, end],
                             where, ORACLE_TOL)
    # The bar: median |error| <= 0.5 mm over every interval end present in both.
    both = (res.layers > 0) & (ref > 0)
    assert np.median(np.abs(res.layers[both] - ref[both])) <= 0.5e-3
    np.testing.assert_array_equal(res.layers[..., 0, 0], res.depth)


def test_interpenetrating_objects_form_one_interval(renderer, meshes):
    """Two spheres that overlap in space: inside matter is their union, one interval where the ray crosses both."""
    objects = [("sphere.ply", pose(t=(0.0, 0.0, 0.02))), ("small_sphere.ply", pose(t=along_view(0.12)))]
    res = render(renderer, meshes, objects, passes=(*BASIC, "layers"), layers=2)
    _, f_exit, fhit = sphere_interval(along_view(0.12), 0.025)
    b_entry, b_exit, _ = sphere_interval((0.0, 0.0, 0.02), 0.05)
    ys, xs = np.nonzero(ndimage.binary_dilation(fhit, iterations=3))  # the oracle is slow: cast where it matters
    x0, y0, x1, y1 = xs.min(), ys.min(), xs.max() + 1, ys.max() + 1
    ref = np.zeros_like(res.layers)
    ref[y0:y1, x0:x1] = raycast_intervals(world_meshes(meshes, objects), K, W, H, CAM, 2, crop=(x0, y0, x1, y1))
    overlap = interior(fhit) & (f_exit > b_entry)  # the front sphere's exit lies inside the big one
    assert overlap.sum() > 100
    assert np.all(res.layers[overlap, 1] == 0)
    assert_close("union exit vs analytic", res.layers[..., 0, 1], b_exit, overlap, ANALYTIC_TOL)
    hit = (res.layers[..., 0, 0] > 0) & (ref[..., 0, 0] > 0)
    assert hit.sum() > 0.9 * ndimage.binary_erosion(fhit, iterations=1).sum()
    assert_close("union entry vs ray-cast", res.layers[..., 0, 0], ref[..., 0, 0], hit, ORACLE_TOL)
    assert_close("union exit vs ray-cast", res.layers[..., 0, 1], ref[..., 0, 1], hit, ORACLE_TOL)


def test_rays_through_more_surfaces_than_recorded_are_reported(renderer, meshes):
    """Three nested spheres put six surfaces on a central ray: L = 1 records 2L + 2 = 4 of them, too few to close
    the union's interval, and says so; L = 2 records 6 and closes it at the outer sphere's exit."""
    c = (0.0, 0.0, 0.02)
    objects = [("sphere.ply", pose(t=c)), ("small_sphere.ply", pose(t=c)),
               ("small_sphere.ply", np.diag([0.5, 0.5, 0.5, 1.0]) @ pose(t=np.array(c) * 2))]
    short = render(renderer, meshes, objects, passes=("depth", "layers"), layers=1)
    _, _, inner_hit = sphere_interval(c, 0.0125)  # the rays that cross all six surfaces
    assert inner_hit.sum() > 50
    assert abs(short.stats["layers_truncated_px"] - inner_hit.sum()) <= boundary(inner_hit).sum()
    assert any("more than 4 surfaces" in w for w in short.warnings)
    full = render(renderer, meshes, objects, passes=("depth", "layers"), layers=2)
    assert full.stats["layers_truncated_px"] == 0 and not full.warnings
    _, z1, _ = sphere_interval(c, 0.05)
    centre = ndimage.binary_erosion(inner_hit, iterations=1)
    assert_close("nested union exit", full.layers[..., 0, 1], z1, centre, ANALYTIC_TOL)
    assert np.all(full.layers[centre, 1] == 0) and np.all(short.layers[centre, 0] == 0)
