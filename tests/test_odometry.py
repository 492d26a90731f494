"""Camera poses by RGB-D odometry (``fusion/odometry.py``) and ``xsection reconstruct --poses``.

The recording is the textured tabletop of ``tests/odometry_fixture.py`` (NumPy: analytic depth, colour a function
of the world point), written in TUM layout by ``tests/tum_fixture.py`` with or without ``groundtruth.txt``.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import require
from odometry_fixture import intrinsics, surface_distance, z_turn
from odometry_fixture import tabletop as textured_tabletop
from tum_fixture import write_masks, write_tum

from xsection_toolkit.dataset_spec.camera import transform_points
from xsection_toolkit.experiments.reconstruct import reconstruct

require("open3d", "pip install -e '.[recordings]'")
from xsection_toolkit.fusion import odometry  # noqa: E402  (after the skip: it needs Open3D)

K = intrinsics(160)
K_ARG = ",".join(str(v) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
VOXEL = 0.004


def tabletop(n, step_deg=3.75):
    rgbs, depths, labels, poses, _ = textured_tabletop(n, step_deg)
    return rgbs, depths, labels, poses


def write_recording(folder, n=24, groundtruth=True, blank=()):
    """The tabletop in TUM layout (+ masks/); frames in ``blank`` have no depth at all. Returns (stems, poses)."""
    rgbs, depths, labels, poses = tabletop(n)
    for i in blank:
        depths[i] = np.zeros_like(depths[i])
    times = 10.0 + np.arange(n) / 30.0
    gt_times = np.concatenate([[times[0] - 0.01], times, [times[-1] + 0.01]])
    stems = write_tum(folder / "tum", depths, rgbs, times, times + 0.002, gt_times, [poses[0], *poses, poses[-1]],
                      with_groundtruth=groundtruth)
    write_masks(folder / "masks", stems, labels)
    return stems, poses


def _mesh_vertices(path) -> np.ndarray:
    import trimesh

    return np.asarray(trimesh.load(path, force="mesh").vertices)


# --- the estimator -----------------------------------------------------------------------------------------------


def test_odometry_follows_a_textured_orbit_in_opencv_axes():
    rgbs, depths, _, truth = tabletop(20, step_deg=5.0)
    result = odometry.estimate_poses(zip(rgbs, depths, [K] * 20), anchor=truth[0], progress=False)
    assert result.tracked == 20 and not result.skipped and result.keyframes[0] == 0
    np.testing.assert_allclose(result.poses[0], truth[0])
    e = odometry.trajectory_errors(result.poses, truth)
    print({k: round(v, 4) for k, v in e.items()})
    # 0.75 m of orbit, 95 degrees: drift within 2 cm and 2 degrees, ATE within 5 mm.
    assert e["path_length_m"] == pytest.approx(0.75, abs=0.01)
    assert e["final_translation_error_m"] < 0.02 and e["final_rotation_error_deg"] < 2.0 and e["ate_rmse_m"] < 0.005
    # Anchored at the true first pose, the estimate lies in the true world: no alignment needed for frame 10.
    assert np.linalg.norm(result.poses[10][:3, 3] - truth[10][:3, 3]) < 0.01


@pytest.mark.slow  # processes or odometry: seconds each, in make test, not the fast tier
def test_frame_to_keyframe_drifts_less_than_frame_to_frame():
    rgbs, depths, _, truth = tabletop(20, step_deg=5.0)
    frames = list(zip(rgbs, depths, [K] * 20))
    key = odometry.trajectory_errors(odometry.estimate_poses(frames, progress=False).poses, truth)
    chain = odometry.trajectory_errors(odometry.estimate_poses(frames, keyframe_deg=0.0, progress=False).poses, truth)
    assert key["final_translation_error_m"] < chain["final_translation_error_m"]


def test_trajectory_errors_on_hand_cases():
    truth = [odometry_pose(0, (0, 0, 0)), odometry_pose(0, (1, 0, 0)), odometry_pose(90, (1, 1, 0))]
    same = odometry.trajectory_errors(truth, truth)
    assert same["ate_rmse_m"] == pytest.approx(0, abs=1e-9) and same["final_rotation_error_deg"] == pytest.approx(0)
    assert same["path_length_m"] == pytest.approx(2.0)
    # The same trajectory in another world frame: no drift, no ATE.
    other = [odometry_pose(30, (5, 1, 2)) @ T for T in truth]
    e = odometry.trajectory_errors(other, truth)
    assert e["final_translation_error_m"] == pytest.approx(0, abs=1e-9) and e["ate_rmse_m"] == pytest.approx(0, abs=1e-9)
    # The last frame 10 cm off along x and turned 6 degrees: that is the drift.
    bad = truth[:2] + [truth[2] @ odometry_pose(6, (0.1, 0, 0))]
    e = odometry.trajectory_errors(bad, truth)
    assert e["final_translation_error_m"] == pytest.approx(0.1) and e["final_rotation_error_deg"] == pytest.approx(6)


def odometry_pose(deg, t):
    return z_turn(deg, t)


def test_a_frame_without_depth_is_skipped_with_its_reason():
    rgbs, depths, _, truth = tabletop(8)
    depths[3] = np.zeros_like(depths[3])
    result = odometry.estimate_poses(zip(rgbs, depths, [K] * 8), progress=False)
    assert result.poses[3] is None and [(s["index"], s["reason"]) for s in result.skipped] == [(3, "no_depth")]
    assert result.tracked == 7
    e = odometry.trajectory_errors([p for p in result.poses if p is not None], [truth[i] for i in range(8) if i != 3])
    assert e["final_translation_error_m"] < 0.01  # tracking goes on past the hole


# --- in xsection reconstruct ----------------------------------------------------------------------------------------


@pytest.mark.slow  # processes or odometry: seconds each, in make test, not the fast tier
def test_a_recording_without_poses_gets_estimated_ones_and_its_surface_lies_within_two_voxels(tmp_path):
    stems, truth = write_recording(tmp_path, n=16, groundtruth=False, blank=(5,))
    report = reconstruct(tmp_path / "tum", tmp_path / "out", intrinsics=K_ARG, masks=str(tmp_path / "masks"),
                         no_thickness=True, voxel_size=VOXEL, progress=False)
    poses = report["poses"]
    assert poses["source"] == "estimated" and poses["mode"] == "auto" and "open3d" in poses["method"]
    assert poses["tracked"] == 15 and poses["skipped"][0]["stem"] == stems[5] and poses["errors_against_recording"] is None
    assert report["frames"]["used"] == 15 and report["frames"]["skipped_by_reason"] == {"no_pose": 1}
    assert "no_depth" in report["frames"]["skipped"][0]["detail"]
    # The world is the first frame's camera: carried into the true world by that frame's true pose.
    v = transform_points(truth[0], _mesh_vertices(tmp_path / "out" / "mesh.ply"))
    median = float(np.median(surface_distance(v)))
    print(f"median surface distance with estimated poses: {median * 1000:.2f} mm")
    assert median < 2 * VOXEL
    from xsection_toolkit.dataset_spec.recordings import RecordingError

    with pytest.raises(RecordingError, match=r"groundtruth\.txt: missing.*--poses estimate"):
        reconstruct(tmp_path / "tum", tmp_path / "rec", intrinsics=K_ARG, masks=str(tmp_path / "masks"),
                    no_thickness=True, poses="recording", progress=False)


@pytest.mark.slow  # processes or odometry: seconds each, in make test, not the fast tier
def test_a_recording_with_poses_uses_them_unless_told_to_estimate(tmp_path):
    write_recording(tmp_path, n=12)
    common = dict(intrinsics=K_ARG, masks=str(tmp_path / "masks"), no_thickness=True, voxel_size=VOXEL, progress=False)
    own = reconstruct(tmp_path / "tum", tmp_path / "own", **common)
    assert own["poses"] == {"source": "recording"} and "poses_s" not in own["timings_s"]
    assert np.median(surface_distance(_mesh_vertices(tmp_path / "own" / "mesh.ply"))) < VOXEL
    from xsection_toolkit.cli import main

    assert main(["reconstruct", str(tmp_path / "tum"), "--out", str(tmp_path / "est"), "--intrinsics", K_ARG, "--masks",
                 str(tmp_path / "masks"), "--no-thickness", "--voxel-size", str(VOXEL), "--poses", "estimate",
                 "--quiet"]) == 0
    est = json.loads((tmp_path / "est" / "report.json").read_text())
    assert est["poses"]["source"] == "estimated" and est["poses"]["mode"] == "estimate"
    errors = est["poses"]["errors_against_recording"]
    assert errors["frames"] == 12 and errors["final_translation_error_m"] < 0.01
    # Anchored at the recording's first pose: the mesh is in the recording's world.
    assert np.median(surface_distance(_mesh_vertices(tmp_path / "est" / "mesh.ply"))) < 2 * VOXEL
