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

from xsection_toolkit.dataset_spec.camera import YCBV_K_0000_0059, look_at, scale_intrinsics
from xsection_toolkit.dataset_spec.raycast import raycast
from xsection_toolkit.dataset_spec.scene import SceneError, scene_from_dict

pytestmark = pytest.mark.blender

W, H = 128, 96
K = scale_intrinsics(np.array(YCBV_K_0000_0059), 0.2)
CAM = look_at([0.25, -0.35, 0.30], [0.0, 0.0, 0.02])
BASIC = ("depth", "instance", "thickness")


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
    tube = trimesh.creation.annulus(r_min=0.025, r_max=0.04, height=0.08, sections=256)
    shapes = {
        "sphere.ply": trimesh.creation.icosphere(subdivisions=5, radius=0.05),
        "small_sphere.ply": trimesh.creation.icosphere(subdivisions=5, radius=0.025),
        "box.obj": trimesh.creation.box(extents=(0.10, 0.06, 0.04)),
        "cylinder.stl": trimesh.creation.cylinder(radius=0.03, height=0.10, sections=128),
        "tube.ply": tube,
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
