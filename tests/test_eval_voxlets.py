"""``xsection eval-voxlets``: the paper's Table 4 on scenes written in Voxlets' layout (``tests/voxlets_fixture.py``,
which shares no code with the reader), with the true thickness as predictions."""

from __future__ import annotations

import json

import pytest
from voxlets_fixture import write_dataset

from xsection_toolkit.cli import main
from xsection_toolkit.experiments.eval_voxlets import PAPER_TABLE4, EvalVoxletsError, eval_voxlets


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("voxlets")
    write_dataset(root / "data", root / "pred", scenes=2)
    return root


def test_eval_voxlets_prints_table4_with_the_paper_rows_and_writes_the_summary(dataset, tmp_path, capsys):
    out = tmp_path / "eval"
    assert main(["eval-voxlets", str(dataset / "data"), "--predictions", str(dataset / "pred"), "--out", str(out),
                 "--quiet"]) == 0
    text = capsys.readouterr().out
    assert "| IoU | 0.622 | 0.234 | 0.440 |" in text and "| Recall | 0.735 | 0.261 | 0.536 |" in text
    assert "mean over scenes" in text and "| scene_00 |" in text and "| scene_01 |" in text
    summary = json.loads((out / "summary.json").read_text())
    assert (out / "table4.md").read_text() == summary["table"]
    assert sorted(summary["scenes"]) == ["scene_00", "scene_01"]
    assert (out / "scene_00" / "mesh.ply").is_file() and (out / "scene_01" / "report.json").is_file()
    scenes = summary["scenes"].values()
    for method in ("df", "ours"):  # the total is the mean of the per-scene figures
        for k in ("iou", "precision", "recall"):
            assert summary["total_mean"][method][k] == pytest.approx(sum(s[method][k] for s in scenes) / 2)
    tp = sum(s["ours"]["tp"] for s in scenes)
    assert summary["total_pooled"]["ours"]["iou"] == pytest.approx(
        tp / sum(s["ours"]["tp"] + s["ours"]["fp"] + s["ours"]["fn"] for s in scenes))
    # True thickness from one view more than doubles DF's IoU and recovers nearly all of the objects.
    ours, df = summary["total_mean"]["ours"], summary["total_mean"]["df"]
    assert ours["iou"] > 2 * df["iou"] and ours["recall"] > 0.9 and 0 < df["iou"] < 0.5, summary["total_mean"]
    assert all(len(s["frames_used"]) == 1 for s in scenes)  # one frame per scene, as the paper
    assert set(summary["paper_table4"]) == set(PAPER_TABLE4)


def test_eval_voxlets_bad_input(dataset, tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["eval-voxlets", str(tmp_path / "empty"), "--predictions", str(dataset / "pred")]) == 2
    assert "no Voxlets scene" in capsys.readouterr().err
    (tmp_path / "pred").mkdir()
    with pytest.raises(EvalVoxletsError, match=r"pred/scene_00: missing \(predictions of scene scene_00"):
        eval_voxlets(dataset / "data", predictions=tmp_path / "pred", progress=False)
    with pytest.raises(EvalVoxletsError, match="exactly one of --checkpoint"):
        eval_voxlets(dataset / "data", progress=False)
