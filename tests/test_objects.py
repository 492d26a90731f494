"""Object sources: the embedded procedural set, YCB layout discovery, mesh folders, errors."""

from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from xsection_toolkit.pipelines import procedural
from xsection_toolkit.pipelines.objects import (
    ObjectSourceError,
    embedded_names,
    embedded_objects,
    is_closed_solid,
    mesh_folder_objects,
    read_mesh,
    ycb_objects,
)
from xsection_toolkit.pipelines.sources import load_object_source

# YCB object-set sizes (Calli et al.), metres, as (x, y, z) of our z-up meshes.
EXPECTED_EXTENT = {
    "master_chef_can": (0.102, 0.102, 0.139),
    "cracker_box": (0.060, 0.158, 0.210),
    "sugar_box": (0.038, 0.089, 0.175),
    "tomato_soup_can": (0.066, 0.066, 0.101),
    "mustard_bottle": (0.095, 0.058, 0.190),
    "tuna_fish_can": (0.085, 0.085, 0.033),
    "banana": (0.047, 0.190, 0.036),
    "bowl": (0.159, 0.159, 0.053),
    "mug": (0.117, 0.080, 0.082),
    "wood_block": (0.085, 0.085, 0.200),
    "foam_brick": (0.050, 0.075, 0.050),
}


@pytest.fixture(scope="module")
def embedded(tmp_path_factory):
    folder = tmp_path_factory.mktemp("objects-cache")
    return folder, embedded_objects(folder)


# ------------------------------------------------------------------------------------------ embedded


def test_embedded_set_is_complete(embedded):
    folder, models = embedded
    assert [m.name for m in models] == sorted(EXPECTED_EXTENT)
    assert sorted(embedded_names()) == sorted(EXPECTED_EXTENT)
    for m in models:
        assert m.source == "embedded" and m.watertight
        assert m.mesh_path == folder / f"{m.name}.obj" and m.mesh_path.is_file()
        assert m.texture_path == folder / f"{m.name}.png" and m.texture_path.is_file()
    assert not list(folder.glob("*.tmp*")), "temporary files left behind"


def test_embedded_meshes_are_closed_outward_and_small(embedded):
    _, models = embedded
    for m in models:
        mem = procedural.BUILDERS[m.name]()
        tm = mem.trimesh()
        assert tm.is_watertight and tm.is_winding_consistent, m.name
        assert tm.volume > 0, f"{m.name}: inward winding"
        assert len(tm.faces) <= 5000, m.name
        # The file as any reader sees it: UV seams split vertices, geometry must still close.
        loaded = read_mesh(m.mesh_path)
        assert is_closed_solid(loaded), m.name
        geom = trimesh.Trimesh(loaded.vertices, loaded.faces)
        geom.merge_vertices(merge_tex=True, merge_norm=True)
        assert geom.volume == pytest.approx(tm.volume, rel=1e-4), m.name
        # Outward: every face normal points away from the solid (a point just outside is not contained).
        c = tm.triangles_center[:: max(1, len(tm.faces) // 50)]
        n = tm.face_normals[:: max(1, len(tm.faces) // 50)]
        assert not tm.contains(c + 1e-4 * n).any(), m.name
        assert tm.contains(c - 1e-4 * n).all(), m.name


def test_embedded_sizes_and_origin(embedded):
    _, models = embedded
    for m in models:
        assert m.extent_m == pytest.approx(EXPECTED_EXTENT[m.name], abs=0.004), m.name
        v = read_mesh(m.mesh_path).vertices
        centre = (v.min(axis=0) + v.max(axis=0)) / 2
        np.testing.assert_allclose(centre, 0.0, atol=1e-6, err_msg=m.name)


def test_embedded_uvs_and_textures(embedded):
    _, models = embedded
    for m in models:
        loaded = read_mesh(m.mesh_path)
        uv = loaded.visual.uv
        assert uv is not None and uv.shape == (len(loaded.vertices), 2), m.name
        assert uv.min() >= 0 and uv.max() <= 1 and np.ptp(uv, axis=0).min() > 0.5, m.name
        mtl = m.mesh_path.with_suffix(".mtl").read_text()
        assert f"map_Kd {m.texture_path.name}" in mtl
        assert f"mtllib {m.name}.mtl" in m.mesh_path.read_text()[:400]
        img = cv2.imread(str(m.texture_path), cv2.IMREAD_UNCHANGED)
        assert img.shape == (256, 256, 3) and img.dtype == np.uint8
        assert img.reshape(-1, 3).std(axis=0).max() > 3, f"{m.name}: flat texture"
    means = {m.name: cv2.imread(str(m.texture_path)).reshape(-1, 3).mean(axis=0) for m in models}
    assert len({tuple(np.round(v / 20)) for v in means.values()}) >= 6, "textures should differ in colour"


def test_embedded_shapes_bowl_nonconvex_mug_has_handle(embedded):
    bowl = procedural.bowl().trimesh()
    assert not bowl.is_convex
    assert bowl.volume < 0.3 * bowl.convex_hull.volume  # a real wall, not a filled cup
    # Wall thickness: a vertical ray down the middle crosses 4 mm of bottom (two hits).
    hits, _, _ = bowl.ray.intersects_location([[0, 0, 1.0]], [[0, 0, -1.0]])
    assert len(hits) == 2 and np.ptp(hits[:, 2]) == pytest.approx(0.004, abs=1e-4)
    mug = procedural.mug().trimesh()
    assert mug.euler_number == 0  # genus 1: the handle is a real loop joined to the wall
    assert mug.body_count == 1


def test_embedded_is_deterministic(tmp_path, embedded):
    folder, _ = embedded
    a = procedural.mug()
    b = procedural.mug()
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_array_equal(a.texture, b.texture)
    again = embedded_objects(tmp_path)
    for m in again:
        for suffix in (".obj", ".mtl", ".png"):
            assert (tmp_path / f"{m.name}{suffix}").read_bytes() == (folder / f"{m.name}{suffix}").read_bytes()


def test_embedded_cache_is_reused_and_repaired(tmp_path):
    first = embedded_objects(tmp_path, names=["sugar_box", "bowl"])
    assert [m.name for m in first] == ["bowl", "sugar_box"]
    obj = tmp_path / "bowl.obj"
    stamp = obj.stat().st_mtime_ns
    (tmp_path / "sugar_box.obj").unlink()  # as if a run died before its last rename
    embedded_objects(tmp_path, names=["sugar_box", "bowl"])
    assert obj.stat().st_mtime_ns == stamp, "complete objects are not rewritten"
    assert (tmp_path / "sugar_box.obj").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        f"{n}{s}" for n in ("bowl", "sugar_box") for s in (".obj", ".mtl", ".png")
    )


def test_embedded_unknown_name():
    with pytest.raises(ObjectSourceError, match=r"objects\.names.*teapot"):
        embedded_objects(Path("/nonexistent-never-created"), names=["teapot"])


# ------------------------------------------------------------------------------------------ YCB


def _write_obj(path: Path, mesh: trimesh.Trimesh, texture: str | None = None) -> None:
    """A textured OBJ as the YCB set ships it: ``mtllib`` + ``usemtl``, ``f v/vt``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = []
    if texture:
        path.with_suffix(".mtl").write_text(f"newmtl m\nKd 1 1 1\nmap_Kd {texture}\n")
        lines += [f"mtllib {path.with_suffix('.mtl').name}", "usemtl m"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in mesh.vertices]
    lines += [f"vt {(i % 7) / 7:.4f} {(i % 5) / 5:.4f}" for i in range(len(mesh.vertices))]
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in mesh.faces]
    path.write_text("\n".join(lines) + "\n")


def _png(path: Path, colour=(10, 200, 30)) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.full((8, 8, 3), colour, np.uint8))


def _open_quad() -> trimesh.Trimesh:
    return trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]], process=False)


@pytest.fixture
def ycb_root(tmp_path):
    root = tmp_path / "ycb"
    can = trimesh.creation.cylinder(0.05, 0.14)
    _write_obj(root / "002_master_chef_can/google_16k/textured.obj", can, "texture_map.png")
    _png(root / "002_master_chef_can/google_16k/texture_map.png")
    # Also a tsdf mesh: google_16k must win.
    _write_obj(root / "002_master_chef_can/tsdf/textured.obj", trimesh.creation.box((1, 1, 1)), "textured.png")
    _png(root / "002_master_chef_can/tsdf/textured.png")
    # Only tsdf, and an open mesh: found, reported not watertight.
    _write_obj(root / "011_banana/tsdf/textured.obj", _open_quad(), "textured.png")
    _png(root / "011_banana/tsdf/textured.png")
    _write_obj(root / "072-a_toy_airplane/google_16k/textured.obj", trimesh.creation.box((0.1, 0.2, 0.05)))
    (root / "099_no_model/poisson").mkdir(parents=True)  # no usable mesh: skipped with a warning
    (root / "readme_folder").mkdir()  # not an object folder
    (root / "notes.txt").write_text("not an object")
    return root


def test_ycb_layout_discovery(ycb_root):
    with pytest.warns(UserWarning, match="099_no_model"):
        models = ycb_objects(ycb_root)
    by = {m.name: m for m in models}
    assert list(by) == ["002_master_chef_can", "011_banana", "072-a_toy_airplane"]
    can = by["002_master_chef_can"]
    assert can.mesh_path == ycb_root / "002_master_chef_can/google_16k/textured.obj"
    assert can.texture_path == ycb_root / "002_master_chef_can/google_16k/texture_map.png"
    assert can.watertight and can.source == "ycb"
    assert can.extent_m == pytest.approx((0.1, 0.1, 0.14), abs=1e-3)
    banana = by["011_banana"]
    assert banana.mesh_path == ycb_root / "011_banana/tsdf/textured.obj"
    assert banana.texture_path == ycb_root / "011_banana/tsdf/textured.png"
    assert not banana.watertight
    assert by["072-a_toy_airplane"].texture_path is None and by["072-a_toy_airplane"].watertight


def test_ycb_names_filter_and_errors(ycb_root, tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the skipped folder is not among the requested ones
        assert [m.name for m in ycb_objects(ycb_root, names=["011_banana"])] == ["011_banana"]
    with pytest.raises(ObjectSourceError, match="025_mug"):
        ycb_objects(ycb_root, names=["025_mug"])
    with pytest.raises(ObjectSourceError, match="does not exist"):
        ycb_objects(tmp_path / "missing")
    empty = tmp_path / "empty"
    (empty / "003_cracker_box/poisson").mkdir(parents=True)
    with pytest.raises(ObjectSourceError, match=r"no YCB object found"), pytest.warns(UserWarning):
        ycb_objects(empty)
    broken = tmp_path / "broken"
    bad = broken / "004_sugar_box/google_16k/textured.obj"
    bad.parent.mkdir(parents=True)
    bad.write_text("v 0 0 0\nf 1 2 3\n")  # face indices point at vertices that do not exist
    with pytest.raises(ObjectSourceError, match=str(bad)):
        ycb_objects(broken)


# ----------------------------------------------------------------------------------------- folder


def test_mesh_folder_discovery(tmp_path):
    root = tmp_path / "meshes"
    _write_obj(root / "cup.obj", trimesh.creation.cylinder(0.04, 0.1), "cup_tex.png")
    _png(root / "cup_tex.png")
    trimesh.creation.box((0.1, 0.2, 0.3)).export(root / "brick.stl")
    trimesh.creation.icosphere(2, 0.05).export(root / "ball.ply")
    _png(root / "ball.png")  # same-stem texture
    trimesh.creation.box((0.05, 0.05, 0.05)).export(root / "cube.glb")
    (root / "kitchen").mkdir()
    _open_quad().export(root / "kitchen" / "sheet.ply")
    (root / ".hidden").mkdir()
    trimesh.creation.box((1, 1, 1)).export(root / ".hidden" / "ignored.stl")
    (root / "readme.txt").write_text("x")
    models = mesh_folder_objects(root)
    by = {m.name: m for m in models}
    assert list(by) == ["ball", "brick", "cube", "cup", "kitchen/sheet"]
    assert by["cup"].texture_path == root / "cup_tex.png"
    assert by["ball"].texture_path == root / "ball.png"
    assert by["brick"].texture_path is None
    assert by["brick"].extent_m == pytest.approx((0.1, 0.2, 0.3))
    assert all(by[n].watertight for n in ("ball", "brick", "cube", "cup"))
    assert not by["kitchen/sheet"].watertight
    assert [m.name for m in mesh_folder_objects(root, names=["cup"])] == ["cup"]


def test_mesh_folder_errors(tmp_path):
    with pytest.raises(ObjectSourceError, match=r"missing.*does not exist"):
        mesh_folder_objects(tmp_path / "missing")
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("no meshes here")
    with pytest.raises(ObjectSourceError, match=rf"{empty}: no mesh file found"):
        mesh_folder_objects(empty)
    for name, data in (("junk.glb", b"\x00not a gltf at all\xff" * 10), ("junk.obj", b"hello world\n"),
                       ("junk.ply", b"ply\nformat nonsense\n")):
        bad = tmp_path / name.replace(".", "_")
        bad.mkdir()
        (bad / name).write_bytes(data)
        with pytest.raises(ObjectSourceError, match=rf"{bad / name}: cannot read mesh"):
            mesh_folder_objects(bad)
    dup = tmp_path / "dup"
    dup.mkdir()
    trimesh.creation.box().export(dup / "a.stl")
    trimesh.creation.box().export(dup / "a.ply")
    with pytest.raises(ObjectSourceError, match="same object name 'a'"):
        mesh_folder_objects(dup)


# --------------------------------------------------------------------------------------- dispatch


def test_load_object_source(tmp_path, ycb_root):
    cache = tmp_path / "cache"
    ms = load_object_source({"type": "embedded", "cache_dir": str(cache), "names": ["mug"]})
    assert [m.name for m in ms] == ["mug"] and (cache / "mug.obj").is_file()
    assert [m.name for m in load_object_source({"type": "folder", "root": str(cache)})] == ["mug"]
    assert [m.name for m in load_object_source(str(cache))] == ["mug"]
    with pytest.warns(UserWarning):
        assert len(load_object_source({"type": "ycb", "root": ycb_root})) == 3
    with pytest.warns(UserWarning):
        assert len(load_object_source(str(ycb_root))) == 3  # layout detected
    with pytest.raises(ObjectSourceError, match=r"objects\.type"):
        load_object_source({"type": "shapenet"})
    with pytest.raises(ObjectSourceError, match=r"objects\.root"):
        load_object_source({"type": "ycb"})
    with pytest.raises(ObjectSourceError, match=r"unknown field.*'rooot'"):
        load_object_source({"type": "folder", "rooot": "x"})
    with pytest.raises(ObjectSourceError, match=r"objects\.names"):
        load_object_source({"type": "embedded", "names": "mug"})
