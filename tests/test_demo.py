"""The whole loop on the embedded default: dataset -> training -> tabletop sequence -> prediction -> fusion."""

import json

import pytest

from xsection_toolkit.experiments.demo import DemoConfig, run_demo

pytestmark = [pytest.mark.blender, pytest.mark.torch, pytest.mark.slow]


def test_demo_trains_a_network_that_beats_the_mean_baseline_and_helps_fusion(renderer, tmp_path):
    cfg = DemoConfig(views_per_object=6, image_width=320, image_height=240, train_steps=100, frames=10,
                     threads=1, progress=False)
    summary = run_demo(tmp_path / "demo", cfg, renderer=renderer)
    cols = summary["eval_2d"]
    model = next(v for k, v in cols.items() if k != "Baseline")
    assert model["abs_rel"] < cols["Baseline"]["abs_rel"], cols
    assert model["rmse"] < cols["Baseline"]["rmse"], cols
    fusion = summary["fusion"]
    assert fusion["Ours (predicted)"]["iou"] > fusion["DF"]["iou"], fusion
    assert fusion["Ours (GT thickness)"]["iou"] >= 2 * fusion["DF"]["iou"], fusion
    report = (tmp_path / "demo" / "REPORT.md").read_text()
    assert "Table 1" in report and "Ours (predicted)" in report
    for name in ("eval_2d.png", "fusion/curves_predicted.png", "summary.json"):
        assert (tmp_path / "demo" / name).exists(), name
    json.loads((tmp_path / "demo" / "summary.json").read_text())
