"""Fusion on tabletop sequences rendered by Blender: thickness fusion against depth-only fusion (the paper's pattern)."""

import json

import pytest

from xsection_toolkit.experiments.fusion_eval import evaluate_sequence
from xsection_toolkit.pipelines.tabletop import TabletopConfig, render_sequence

pytestmark = pytest.mark.blender


@pytest.mark.parametrize("noise", [False, True], ids=["clean", "noise+holes"])
def test_gt_thickness_quadruples_iou_and_recall_of_df(renderer, tmp_path, noise):
    cfg = TabletopConfig(frames=12, width=320, height=240, render_rgb=False, arc_deg=150,
                         depth_noise_m=0.002 if noise else 0.0, hole_fraction=0.3 if noise else 0.0)
    seq = render_sequence(cfg, tmp_path / "seq", progress=False, renderer=renderer)
    result = evaluate_sequence(seq, tmp_path / "report", frames=12, progress=False)
    df, ours = result["table"]["DF"], result["table"]["Ours (GT thickness)"]
    # Measured (bpy 5.0.1, this configuration; clean / noise+holes): IoU 4.36x / 4.20x, recall 4.86x / 4.70x,
    # precision 0.46 -> 0.71 / 0.46 -> 0.70, IoU 0.70 / 0.69. Bounds keep a margin for noise but fail a
    # regression that halves the gain.
    assert ours["iou"] >= 3.5 * df["iou"], result["table"]
    assert ours["recall"] >= 4 * df["recall"], result["table"]
    assert ours["precision"] >= df["precision"] + 0.15, result["table"]
    assert ours["iou"] > 0.6
    written = {p.name for p in (tmp_path / "report").iterdir()}
    assert {"report.md", "metrics_gt_thickness.csv", "curves_gt_thickness.png", "summary.json"} <= written
    assert any(n.startswith("mesh_") and n.endswith(".ply") for n in written)
    rows = json.loads((tmp_path / "report" / "metrics_gt_thickness.json").read_text())
    assert "occupancy_rule" in json.dumps(rows)


def test_layers_sequence_and_l_layer_fusion_beat_the_first_layer_on_a_mug_and_a_bowl(renderer, tmp_path):
    import numpy as np

    from xsection_toolkit.dataset_spec.sequence import load_frames

    cfg = TabletopConfig(objects=("bowl", "mug", "master_chef_can"), frames=6, width=160, height=120,
                         render_rgb=False, arc_deg=150, layers=3, slots=((0.0, 0.0), (0.15, 0.0), (-0.03, 0.145)))
    seq = render_sequence(cfg, tmp_path / "seq", progress=False, renderer=renderer)
    f = next(load_frames(seq, 1))
    assert f["layers"].shape == (120, 160, 3, 2) and f["layers"].dtype == np.float32
    obj = f["instance"] > 0
    np.testing.assert_array_equal(f["layers"][..., 0, 0][obj], f["depth_clean"][obj])
    result = evaluate_sequence(seq, tmp_path / "report", frames=6, voxel_size=0.004, rule="inside", progress=False)
    first, multi = result["per_object"]["Ours (GT thickness)"], result["per_object"]["L-layer GT thickness (L=3)"]
    # Measured (bpy 5.0.1, this configuration): see BENCHMARKS.md "Multi-layer fusion" for the full-size run.
    for name in ("bowl", "mug"):
        assert multi[name]["iou"] >= first[name]["iou"] + 0.03, result["per_object"]
        assert multi[name]["recall"] > first[name]["recall"], result["per_object"]
    can = "master_chef_can"
    assert abs(multi[can]["iou"] - first[can]["iou"]) < 0.02, "a convex object gains nothing from further layers"
    assert (tmp_path / "report" / "curves_layers.png").exists()
