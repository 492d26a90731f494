"""Tabletop sequences: frames on a camera orbit with ground truth that agrees with the ray-cast oracle."""

import numpy as np
import pytest
import trimesh

from xsection_toolkit.dataset_spec.raycast import raycast
from xsection_toolkit.dataset_spec.sequence import load_description, load_frames
from xsection_toolkit.pipelines.tabletop import TabletopConfig, render_sequence

pytestmark = pytest.mark.blender


def test_sequence_frames_and_description(renderer, tmp_path):
    cfg = TabletopConfig(objects=("tomato_soup_can", "cracker_box"), frames=3, width=160, height=120, samples=2,
                         hole_fraction=0.5, render_rgb=False)
    out = render_sequence(cfg, tmp_path / "seq", progress=False, renderer=renderer)
    desc = load_description(out)
    frames = list(load_frames(out))
    assert len(frames) == 3 and desc["table_instance"] == 3
    poses = [f["world_from_camera"] for f in frames]
    assert not np.allclose(poses[0], poses[1])  # the camera moves
    f = frames[1]
    assert set(np.unique(f["instance"])) >= {1, 2, 3}
    assert (f["depth"] == 0).sum() > (f["depth_clean"] == 0).sum()  # holes were added
    meshes = [trimesh.load(o["mesh"], force="mesh", process=False).apply_transform(np.array(o["world_from_object"]))
              for o in desc["objects"]]
    meshes.append(trimesh.load(desc["table"]["mesh"], force="mesh").apply_transform(np.array(desc["table"]["world_from_object"])))
    ref = raycast(meshes, f["K"], 160, 120, f["world_from_camera"])
    both = (ref.instance > 0) & (ref.instance == f["instance"])
    assert both.sum() / max((ref.instance > 0).sum(), 1) > 0.98
    assert np.median(np.abs(ref.depth[both] - f["depth_clean"][both])) < 5e-4
    # A rerun keeps the frames already rendered.
    mtime = (out / "frames" / "000001.npz").stat().st_mtime_ns
    render_sequence(cfg, out, progress=False, renderer=renderer)
    assert (out / "frames" / "000001.npz").stat().st_mtime_ns == mtime
