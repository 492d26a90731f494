"""YCB-Video-aligned pipeline on a fixture in the exact real layout whose depth was rendered by Blender."""

from __future__ import annotations

import sys

import h5py
import numpy as np
import pytest
import scipy.io

from xsection_toolkit.dataset_spec import shards as spec
from xsection_toolkit.dataset_spec.crop import crop_and_resize
from xsection_toolkit.pipelines import ycbv_pipeline
from xsection_toolkit.pipelines.validate import validate_dataset
from xsection_toolkit.pipelines.ycbv import YCBVideo, YCBVideoError
from xsection_toolkit.pipelines.ycbv_fixture import write_fixture
from xsection_toolkit.pipelines.ycbv_pipeline import YCBVConfig, YCBVPipeline, blender_depth_fn

pytestmark = pytest.mark.blender

WRONG = (60, 2)


@pytest.fixture(scope="module")
def fixture_root(tmp_path_factory, renderer):
    root = tmp_path_factory.mktemp("ycbv")
    info = write_fixture(root, videos=(1, 60), frames_per_video=3, depth_fn=blender_depth_fn(renderer),
                         wrong_pose_frames={WRONG: {"object": 0, "translation_m": (0.03, 0.0, 0.0)}})
    return root, info


@pytest.fixture(scope="module")
def dataset(fixture_root, tmp_path_factory, renderer):
    root, _ = fixture_root
    out = tmp_path_factory.mktemp("ycbv-out") / "ds"
    config = YCBVConfig(frames_per_video=3, frames_per_shard=4, min_visible_px=100)
    pipeline = YCBVPipeline(root, config)
    report = ycbv_pipeline.run(root, config, out, progress=False, renderer=renderer)
    return out, report, pipeline


def load(out):
    rows = []
    for path in spec.shard_paths(out):
        with h5py.File(path, "r") as h5:
            for r in range(int(h5.attrs["num_samples"])):
                rows.append(spec.read_sample(h5, r))
    return rows


def test_shards_pass_validate_and_carry_real_metadata(dataset):
    out, report, pipeline = dataset
    result = validate_dataset(out)
    assert result.ok, result.problems
    assert report["complete"] and report["items_rendered"] == 6
    manifest = spec.read_manifest(out)
    assert manifest["source"] == "real" and manifest["object_names"] == YCBVideo(pipeline.data.root).classes
    rows = load(out)
    assert {int(r["sequence"]) for r in rows} == {1, 60}
    assert all(r["frame"] >= 1 for r in rows)
    with h5py.File(spec.shard_paths(out)[0], "r") as h5:
        assert h5.attrs["source"] == "real"


def test_alignment_is_submillimetre_and_drops_the_wrong_pose_by_default(dataset, fixture_root):
    out, report, _ = dataset
    _, info = fixture_root
    wrong_class = info["wrong_pose_frames"][WRONG]["class_name"]
    rows = load(out)
    names = spec.read_manifest(out)["object_names"]
    assert not [r for r in rows if (int(r["sequence"]), int(r["frame"])) == WRONG
                and names[int(r["object_id"])] == wrong_class]
    assert report["stats"]["objects_rejected_alignment"] == 1
    assert max(float(r["align_median_m"]) for r in rows) < 1e-3
    assert min(r["params"]["align_iou"] for r in rows) > 0.95


def test_alignment_measures_the_wrong_pose_over_the_union(fixture_root, renderer):
    """The labels follow the (wrong) annotated pose, as in the real dataset: the depth over the union catches it."""
    root, info = fixture_root
    pipeline = YCBVPipeline(root, YCBVConfig(min_align_iou=None, max_align_bad_fraction=None, min_visible_px=100))
    rows = pipeline.render_frame(renderer, *WRONG, __import__("collections").defaultdict(float))
    wrong_class = info["wrong_pose_frames"][WRONG]["class_name"]
    bad = [r for r in rows if r["params"]["class_name"] == wrong_class]
    assert len(bad) == 1
    assert bad[0]["params"]["align_iou"] > 0.95  # the label agrees with the wrong pose ...
    assert bad[0]["params"]["align_bad_fraction"] > 0.3  # ... the real depth does not
    assert float(bad[0]["align_p90_m"]) > 0.05


def test_fixture_depth_is_the_same_whatever_the_session_rendered_before(renderer, monkeypatch):
    """The alignment check compares two data renders made at different points of one session (the fixture's depth,
    the pipeline's render). Both must be functions of their own scene: RGB views at other sample counts, other
    pixel grids and evicted meshes in between change no pixel."""
    from xsection_toolkit.blender_addon import renderer as render_core
    from xsection_toolkit.dataset_spec.config import load_config
    from xsection_toolkit.pipelines.synthetic import SyntheticDataset
    from xsection_toolkit.pipelines.ycbv import default_intrinsics
    from xsection_toolkit.pipelines.ycbv_fixture import default_models

    monkeypatch.setattr(render_core, "MAX_CACHED_MESHES", 4)  # each fixture render then evicts the last one's
    models = default_models()
    names = ("002_master_chef_can", "003_cracker_box", "061_foam_brick")
    meshes = [models[n].copy().apply_translation(t) for n, t in
              zip(names, ((-0.1, 0.0, 0.8), (0.1, 0.02, 0.9), (0.0, 0.1, 0.7)))]
    depth_fn = blender_depth_fn(renderer)
    first_depth, first_label = depth_fn(meshes, (2, 3, 21), default_intrinsics(1), 640, 480)
    assert (first_label == 21).sum() > 100 and set(np.unique(first_label)) == {0, 2, 3, 21}
    for samples, region in ((16, "crop"), (2, "crop"), (4, "full")):
        config = load_config(None, {"views_per_object": 1, "image": {"width": 96, "height": 72, "intrinsics": "nyu"},
                                    "background": {"type": "none"}, "render": {"samples": samples, "region": region}})
        ds = SyntheticDataset(config)
        assert renderer.render(ds.scene(ds.plan(0))).rgb is not None
        depth, label = depth_fn(meshes, (2, 3, 21), default_intrinsics(1), 640, 480)
        assert np.array_equal(label, first_label), f"after RGB at {samples} spp ({region})"
        assert np.array_equal(depth, first_depth), f"after RGB at {samples} spp ({region})"


def assert_rejected(report: dict, out, capfd, expected: int = 1) -> None:
    """``objects_rejected_alignment == expected``, or fail with every object's alignment figures (also written
    past pytest's capture, so that a CI log says whether a threshold was borderline or a render stale)."""
    got = report["stats"]["objects_rejected_alignment"]
    if got == expected:
        return
    dropped = [line for line in capfd.readouterr().err.splitlines() if "dropped" in line]
    kept = [(int(r["frame"]), r["params"]["class_name"], round(r["params"]["align_iou"], 3),
             round(1000 * float(r["align_median_m"]), 2), round(r["params"]["align_bad_fraction"], 3))
            for r in load(out)]
    why = (f"objects_rejected_alignment {got} (want {expected}); stats {dict(report['stats'])}; dropped: {dropped}; "
           f"kept (frame, class, IoU, median mm, bad fraction): {kept}")
    print(f"\nYCB-Video alignment count wrong: {why}", file=sys.__stderr__, flush=True)
    raise AssertionError(why)


def test_alignment_thresholds_filter_the_wrong_pose(fixture_root, tmp_path, renderer, capfd):
    import argparse

    root, _ = fixture_root
    config = YCBVConfig(frames_per_video=3, frames_per_shard=4, min_visible_px=100, max_align_median_m=0.005,
                        min_align_iou=None, max_align_bad_fraction=None)
    report = ycbv_pipeline.run(root, config, tmp_path / "filtered", progress=False, renderer=renderer)
    assert_rejected(report, tmp_path / "filtered", capfd)
    p = argparse.ArgumentParser()
    ycbv_pipeline.cli_add_arguments(p)
    args = p.parse_args(["--root", str(root), "--out", "x", "--max-align-median-mm", "0", "--min-align-iou", "0"])
    config = ycbv_pipeline.config_from_args(args)
    assert config.max_align_median_m == 0.0 and config.min_align_iou == 0.0  # 0 is a threshold, not "off"
    assert config.max_align_bad_fraction == 0.2 and config.align_tolerance_m == 0.02


def test_a_2cm_pose_error_is_caught_by_default(tmp_path, renderer, capfd):
    root = tmp_path / "ycbv2"
    info = write_fixture(root, videos=(60,), frames_per_video=2, depth_fn=blender_depth_fn(renderer),
                         wrong_pose_frames={(60, 2): {"object": 0, "translation_m": (0.02, 0.0, 0.0)}})
    wrong_class = info["wrong_pose_frames"][(60, 2)]["class_name"]
    report = ycbv_pipeline.run(root, YCBVConfig(frames_per_video=2, min_visible_px=100), tmp_path / "out",
                               progress=False, renderer=renderer)
    assert_rejected(report, tmp_path / "out", capfd)
    rows = load(tmp_path / "out")
    assert not [r for r in rows if int(r["frame"]) == 2 and r["params"]["class_name"] == wrong_class]
    kept_in_frame_2 = sum(int(r["frame"]) == 2 for r in rows)
    assert kept_in_frame_2 == len(info["objects"][(60, 2)]) - 1 - report["stats"].get("objects_rejected_neighbour", 0)
    assert validate_dataset(tmp_path / "out").ok


def test_crops_are_pixel_aligned_with_the_label_mask(dataset, fixture_root):
    out, _, pipeline = dataset
    data = pipeline.data
    for r in load(out)[:6]:
        frame = data.read_frame(int(r["sequence"]), int(r["frame"]))
        cls = int(r["object_id"]) + 1
        expected = crop_and_resize(frame.label == cls, r["crop_box"], (128, 96), "mask")
        np.testing.assert_array_equal(r["mask"], expected)
        np.testing.assert_array_equal(r["rgb"], crop_and_resize(frame.rgb, r["crop_box"], (128, 96), "linear"))
        # Rendered thickness lives on the object: none of it outside the real silhouette (the crop rule).
        assert np.count_nonzero(r["thickness"][r["mask"] == 0]) == 0
        assert r["thickness"][r["mask"] == 1].mean() > 0.01


def test_bad_inputs_name_the_file(fixture_root, tmp_path, renderer):
    import shutil

    root, _ = fixture_root
    broken = tmp_path / "broken"
    shutil.copytree(root, broken)
    data = YCBVideo(broken)
    cls = data.read_frame(1, 1).objects[0].class_name
    (broken / "models" / cls / "textured.obj").unlink()
    with pytest.raises(YCBVideoError, match=f"{cls}"):
        ycbv_pipeline.run(broken, YCBVConfig(frames_per_video=1, videos=[1]), tmp_path / "o1", progress=False,
                          renderer=renderer)
    assert not list((tmp_path / "o1").rglob("*.h5"))
    meta = broken / "data" / "0060" / "000001-meta.mat"
    m = scipy.io.loadmat(meta)
    m["intrinsic_matrix"] = np.eye(4)
    scipy.io.savemat(meta, {k: v for k, v in m.items() if not k.startswith("__")})
    with pytest.raises(YCBVideoError, match=r"000001-meta.mat.*intrinsic_matrix"):
        ycbv_pipeline.run(broken, YCBVConfig(frames_per_video=3, videos=[60]), tmp_path / "o2", progress=False,
                          renderer=renderer)
    import cv2

    depth = broken / "data" / "0060" / "000002-depth.png"
    cv2.imwrite(str(depth), np.zeros((240, 320), np.uint16))
    with pytest.raises(YCBVideoError, match=r"000002-depth.png"):
        data.read_frame(60, 2)


def test_ycbv_video_fusion_with_rendered_thickness_beats_df(fixture_root, tmp_path, renderer):
    """The paper's multi-frame evaluation through the YCB-Video reader, on the authors' 256^3 grid convention."""
    from xsection_toolkit.experiments.fusion_eval import evaluate_ycbv_video

    root, _ = fixture_root
    result = evaluate_ycbv_video(root, 1, tmp_path / "fuse", frames=3, progress=False, renderer=renderer)
    df, ours = result["table"]["DF"], result["table"]["Ours (GT thickness)"]
    assert result["settings"]["grid_shape"] == [256, 256, 256]
    # Measured (bpy 5.0.1, this fixture): IoU 5.38x, recall 6.19x, precision 0.48 -> 0.74.
    assert ours["iou"] >= 4.5 * df["iou"] and ours["recall"] >= 5 * df["recall"], result["table"]
    assert ours["precision"] >= df["precision"] + 0.15, result["table"]
    assert (tmp_path / "fuse" / "report.md").exists() and (tmp_path / "fuse" / "curves_gt_thickness.png").exists()


@pytest.mark.torch
def test_trainer_reads_real_shards_with_holes_for_inpainting(dataset):
    """The fine-tuning path: YCB-Video-aligned shards feed the trainer's dataset like synthetic ones."""
    from xsection_toolkit.trainer.data import ShardDataset

    out, _, _ = dataset
    train = ShardDataset(out, "train", "ds", inpaint=True)
    val = ShardDataset(out, "val", "ds")
    assert len(train) + len(val) == len(load(out)) and len(train) > 0
    x, t, m = train[0]
    assert tuple(x.shape) == (2, 96, 128) and tuple(t.shape) == (1, 96, 128) and tuple(m.shape) == (1, 96, 128)
    assert float(t[m > 0].mean()) > 0.01


def _fields(out) -> dict:
    got = {}
    for path in spec.shard_paths(out):
        with h5py.File(path, "r") as h5:
            got[path.name] = {f: h5[f][()] for f in ("depth", "mask", "thickness", "crop_box", "sample_index")}
    return got


def _assert_same_shards(a, b) -> None:
    ga, gb = _fields(a), _fields(b)
    assert ga.keys() == gb.keys() and ga
    for shard, fields in ga.items():
        for name, value in fields.items():
            np.testing.assert_array_equal(value, gb[shard][name], err_msg=f"{shard} {name}")


def test_workers_render_the_same_shards_as_one_process(dataset, fixture_root, tmp_path):
    """The one shard engine gives YCB-Video what it gives the synthetic pipeline: ``--workers``."""
    root, _ = fixture_root
    out, _, _ = dataset
    config = YCBVConfig(frames_per_video=3, frames_per_shard=4, min_visible_px=100)
    report = ycbv_pipeline.run(root, config, tmp_path / "par", workers=2, progress=False)
    assert report["complete"] and report["items_rendered"] == 6
    assert validate_dataset(tmp_path / "par").ok
    _assert_same_shards(out, tmp_path / "par")


@pytest.mark.slurm
def test_slurm_array_renders_the_same_shards_as_one_process(dataset, fixture_root, tmp_path):
    """... and ``--slurm``: a real array job on the cluster .ci/run starts."""
    from conftest import missing
    from test_cluster import slurm_up

    from xsection_toolkit.pipelines import engine

    if not slurm_up():
        missing("a SLURM cluster", "sinfo does not answer (scripts/slurm-up.sh starts one)")
    root, _ = fixture_root
    out, _, _ = dataset
    config = YCBVConfig(frames_per_video=3, frames_per_shard=4, min_visible_px=100)
    report = engine.run_on_slurm(ycbv_pipeline.job(root, config), tmp_path / "cluster",
                                 options=engine.SlurmOptions(tasks=2, cpus_per_task=1), name="xsection-ycbv-test",
                                 progress=False)
    assert report["complete"] and validate_dataset(tmp_path / "cluster").ok
    _assert_same_shards(out, tmp_path / "cluster")
