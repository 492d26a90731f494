"""Clutter in the synthetic pipeline: the plan, the placement geometry, the config, and cluttered renders
(real Blender) whose occluded fraction, amodal masks and distractors are recorded and validated."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.dataset_spec.camera import invert_rigid, transform_points
from xsection_toolkit.dataset_spec.config import ConfigError, load_config
from xsection_toolkit.pipelines import clutter, plan, synthetic

CLUTTER = {"enabled": True, "distractors": [1, 3], "occlusion": [0.1, 0.5]}
SMALL = {
    "objects": {"type": "embedded", "names": ["tomato_soup_can", "cracker_box", "mug"]},
    "views_per_object": 2, "samples_per_shard": 2,
    "image": {"width": 320, "height": 240, "intrinsics": "nyu"},
    "background": {"type": "procedural", "count": 4},
    "render": {"samples": 1, "denoise": False},
    "camera": {"distance_m": [0.4, 0.7], "elevation_deg": [10.0, 40.0]},
    "crop": {"width": 64, "height": 48},
}


def config(tmp_path, **changes):
    cfg = {**json.loads(json.dumps(SMALL)), **changes}
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return load_config(path)


def test_plan_clutter_is_a_pure_function_and_leaves_the_sample_plan_alone(tmp_path):
    cfg = config(tmp_path, clutter=CLUTTER)
    a = plan.plan_clutter(cfg, 3, 0, 1, 2)
    b = plan.plan_clutter(cfg, 3, 0, 1, 2)
    assert a.goal == b.goal and len(a.distractors) == len(b.distractors)
    for x, y in zip(a.distractors, b.distractors):
        np.testing.assert_array_equal(x.rotation, y.rotation)
        assert (x.object_u, x.front, x.material) == (y.object_u, y.front, y.material)
    other = plan.plan_clutter(cfg, 3, 0, 1, 3)
    assert other.goal == a.goal and other.target_rest_u == a.target_rest_u  # one goal per search
    assert plan.plan_clutter(cfg, 3, 0, 2, 2).goal != a.goal
    assert 0.1 <= a.goal <= 0.5 and 1 <= len(a.distractors) <= 3
    plain = config(tmp_path)
    ds_c, ds_p = synthetic.SyntheticDataset(cfg), synthetic.SyntheticDataset(plain)
    for i in range(4):  # same views, lights and backgrounds with and without clutter
        pc, pp = ds_c.plan(i), ds_p.plan(i)
        np.testing.assert_array_equal(pc.world_from_camera, pp.world_from_camera)
        assert pc.lights == pp.lights and pc.background_id == pp.background_id


def test_old_configs_keep_their_hash_and_clutter_changes_it(tmp_path):
    old = {k: v for k, v in load_config(None).items() if k != "clutter"}
    old["render"] = {k: v for k, v in old["render"].items() if k != "layers"}
    h = spec.config_hash(synthetic._hashed_config(old))
    assert spec.config_hash(synthetic._hashed_config(load_config(None))) == h
    off = load_config(None, {"clutter": {"enabled": False, "distractors": [2, 5]}})
    assert spec.config_hash(synthetic._hashed_config(off)) == h  # disabled clutter changes nothing drawn
    on = load_config(None, {"clutter": {"enabled": True}})
    assert spec.config_hash(synthetic._hashed_config(on)) != h
    assert spec.config_hash(synthetic._hashed_config(load_config(None, {"render": {"layers": 2}}))) != h


@pytest.mark.parametrize("changes, message", [
    ({"clutter": {"enabled": True, "occlusion": [0.6, 0.2]}}, "field 'clutter.occlusion': low 0.6 exceeds high 0.2"),
    ({"clutter": {"enabled": True, "distractors": [3, 1]}}, "field 'clutter.distractors': low 3 exceeds high 1"),
    ({"clutter": {"enabled": True, "occlusion": [0.0, 1.5]}}, "clutter.occlusion"),
    ({"clutter": {"enabled": True, "source": "other"}}, "clutter.source"),
    ({"clutter": {"enabled": True, "colour": 1}}, "clutter"),
    ({"render": {"layers": 0}}, "render.layers"),
])
def test_bad_clutter_configs_name_the_field(tmp_path, changes, message):
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(changes))
    with pytest.raises(ConfigError, match=rf"bad.yaml.*{message}"):
        load_config(path)


def test_support_plane_needs_a_camera_above_it(tmp_path):
    cfg = config(tmp_path, clutter={**CLUTTER, "support_plane": True}, camera={"elevation_deg": [-10.0, 40.0]})
    with pytest.raises(ConfigError, match=r"clutter.support_plane.*camera.elevation_deg"):
        synthetic.SyntheticDataset(cfg)


@pytest.mark.parametrize("support_plane", [False, True], ids=["free", "plane"])
def test_placements_do_not_interpenetrate_rest_on_the_plane_and_stay_in_front_of_the_camera(tmp_path, support_plane):
    cfg = config(tmp_path, clutter={**CLUTTER, "support_plane": support_plane, "distractors": [2, 4]})
    ds = synthetic.SyntheticDataset(cfg)
    estimates = []
    for i in range(ds.num_samples):
        p = ds.plan(i)
        pl = ds.placer.place(p)
        estimates.append(pl.estimate)
        target = ds.placer.info("target", p.object_id)
        objs = [(pl.target_pose, target)] + [(pose, ds.placer.info("distractor", sid))
                                              for sid, pose, _ in pl.distractors]
        world = [transform_points(T, info.vertices) for T, info in objs]
        cam = invert_rigid(p.world_from_camera)
        for pts in world:
            assert transform_points(cam, pts)[:, 2].min() > 0.04  # every object in front of the camera
        if support_plane:
            for pts in world:  # every object rests on the plane: lowest point on it, none below
                assert pts[:, 2].min() == pytest.approx(pl.plane_z + clutter.REST_GAP_M, abs=1e-9)
        # Convex hulls apart: no vertex of one lies inside another's hull (they do not interpenetrate).
        import trimesh

        for a in range(len(world)):
            hull = trimesh.Trimesh(world[a]).convex_hull
            for b in range(len(world)):
                if a != b:
                    assert not hull.contains(world[b]).any(), (i, a, b)
    assert max(estimates) > 0.1  # the search does find occluding placements


def test_projected_estimate_of_a_centred_occluder(tmp_path):
    """A sphere in front of a same-sized sphere, on the view axis: the estimate says fully hidden; moved off by
    the sum of their image radii it says not hidden at all."""
    import trimesh

    info = clutter.mesh_info(trimesh.creation.icosphere(subdivisions=3, radius=0.05), rest_poses=False)
    K = np.array([[500.0, 0, 160], [0, 500.0, 120], [0, 0, 1]])
    from xsection_toolkit.dataset_spec.camera import look_at

    cam = look_at(np.array([0.0, -1.0, 0.0]), np.zeros(3))
    near = np.eye(4)
    near[:3, 3] = (0.0, -0.5, 0.0)  # half way: its image is twice the target's
    full = clutter.Placement(np.eye(4), [(0, near, {})])
    assert clutter.projected_occlusion(full, info, [info], K, cam) == pytest.approx(1.0)
    aside = near.copy()
    aside[:3, 3] = (0.05 * 0.5 + 0.05 + 0.01, -0.5, 0.0)
    assert clutter.projected_occlusion(clutter.Placement(np.eye(4), [(0, aside, {})]), info, [info], K, cam) < 0.02
    assert clutter.occluded_fraction(np.eye(3, dtype=bool), np.ones((3, 3), bool)) == pytest.approx(2 / 3)


# -- cluttered renders (real Blender) --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cluttered(tmp_path_factory, renderer):
    root = tmp_path_factory.mktemp("cluttered")
    cfg = config(root, clutter={**CLUTTER, "support_plane": True}, render={"samples": 1, "denoise": False, "layers": 3})
    report = synthetic.run(cfg, root / "data", progress=False, renderer=renderer)
    return root / "data", cfg, report


@pytest.mark.blender
def test_cluttered_dataset_records_occlusion_amodal_masks_distractors_and_layers(cluttered):
    import h5py

    from xsection_toolkit.pipelines.validate import validate_dataset

    root, cfg, report = cluttered
    assert report["complete"] and report["num_samples"] == 6
    result = validate_dataset(root)
    assert result.ok, result.problems
    lo, hi = cfg["clutter"]["occlusion"]
    warnings = spec.read_manifest(root)["warnings"]
    for path in spec.shard_paths(root):
        with h5py.File(path, "r") as h5:
            assert h5["layers"].shape == (2, 3, 2, 48, 64) and h5["amodal_mask"].dtype == np.uint8
            mask, amodal, occ = h5["mask"][()], h5["amodal_mask"][()], h5["occluded_fraction"][()]
            params = [json.loads(p) for p in h5["params"][()]]
            poses = h5["world_from_object"][()]
        assert (mask <= amodal).all()
        for k, p in enumerate(params):
            assert lo <= occ[k] <= hi or any("outside clutter.occlusion" in w for w in warnings), (occ[k], warnings)
            assert 1 <= len(p["distractors"]) <= 3 and p["support_plane_z"] is not None
            for d in p["distractors"]:
                assert d["object"] in SMALL["objects"]["names"] and np.asarray(d["world_from_object"]).shape == (4, 4)
            assert abs(p["occlusion_estimate"] - occ[k]) < 0.25  # the projected estimate is a fair guess
            assert poses[k][2, 3] > p["support_plane_z"]  # the target stands on the plane
    assert max(float(np.max(h5py.File(p, "r")["occluded_fraction"][()])) for p in spec.shard_paths(root)) > lo


@pytest.mark.blender
def test_cluttered_sample_is_deterministic_and_its_distractors_really_occlude(cluttered, renderer):
    root, cfg, _ = cluttered
    ds = synthetic.SyntheticDataset(cfg)
    a = synthetic.render_sample(ds, renderer, 3)
    b = synthetic.render_sample(ds, renderer, 3)
    np.testing.assert_array_equal(a["amodal_mask"], b["amodal_mask"])
    np.testing.assert_array_equal(a["layers"], b["layers"])
    assert a["params"]["distractors"] == b["params"]["distractors"]
    # Rendered again without its distractors, the target's visible silhouette is its amodal one.
    p = ds.plan(3, a["params"]["attempt"])
    placement = ds.placer.place(p, a["params"]["clutter_attempt"])
    placement.distractors = []
    alone = renderer.render(ds.scene(p, placement)).full_frame()
    from xsection_toolkit.dataset_spec.crop import crop_mask_of

    np.testing.assert_array_equal(crop_mask_of(alone["instance"] == 1, a["crop_box"], (64, 48)), a["amodal_mask"])


@pytest.mark.blender
def test_validator_catches_corrupted_rendered_cluttered_shards(cluttered, tmp_path):
    import shutil

    import h5py

    from xsection_toolkit.pipelines.validate import validate_dataset

    root = tmp_path / "data"
    shutil.copytree(cluttered[0], root)
    path = spec.shard_paths(root)[0]
    with h5py.File(path, "a") as h5:
        amodal = h5["amodal_mask"][()]
        amodal[0][h5["mask"][0] > 0] = 0  # the visible silhouette outside the amodal one
        h5["amodal_mask"][...] = amodal
        layers = h5["layers"][()]
        on = layers[1, 0, 1] > 0
        layers[1, 0, 1][on] = layers[1, 0, 0][on] - 0.001  # exits before it enters
        h5["layers"][...] = layers
    problems = validate_dataset(root).problems
    assert any("'mask' 1 where 'amodal_mask' is 0 in samples [0]" in p for p in problems), problems
    assert any("'layers' entry > exit in samples [1]" in p for p in problems), problems
    assert any("'amodal_mask': data differ from the content checksum" in p for p in problems), problems


@pytest.mark.blender
def test_cluttered_crops_match_full_frame_renders(cluttered, renderer):
    """The render region covers the whole crop, so distractors and the plane beside the target are not cut off."""
    _, cfg, _ = cluttered
    full_cfg = json.loads(json.dumps(cfg))
    full_cfg["render"]["region"] = "full"
    ds_crop, ds_full = synthetic.SyntheticDataset(cfg), synthetic.SyntheticDataset(full_cfg)
    for index in range(ds_crop.num_samples):
        a = synthetic.render_sample(ds_crop, renderer, index)
        b = synthetic.render_sample(ds_full, renderer, index)
        np.testing.assert_array_equal(a["crop_box"], b["crop_box"])
        for key in ("mask", "amodal_mask"):
            np.testing.assert_array_equal(a[key], b[key])
        np.testing.assert_allclose(a["depth"], b["depth"], atol=1e-5)
        np.testing.assert_allclose(a["layers"], b["layers"], atol=1e-5)
        assert np.abs(a["rgb"].astype(int) - b["rgb"].astype(int)).mean() < 3.0, index


def test_a_camera_under_the_support_plane_is_a_view_to_draw_again(tmp_path):
    from xsection_toolkit.dataset_spec.camera import look_at

    cfg = config(tmp_path, clutter={**CLUTTER, "support_plane": True})
    ds = synthetic.SyntheticDataset(cfg)
    p = ds.plan(0)
    draw = plan.plan_clutter(cfg, 0, 0, 0, 0)
    target = ds.placer.info("target", p.object_id)
    sources = [ds.placer.info("distractor", i) for i in range(len(ds.placer.distractor_objects))]
    above = clutter.place(draw, p.world_from_object, target, sources, look_at(np.array([0.5, 0, 0.3]), np.zeros(3)), True)
    below = clutter.place(draw, p.world_from_object, target, sources, look_at(np.array([0.5, 0, -0.3]), np.zeros(3)), True)
    assert above.camera_above and not below.camera_above
