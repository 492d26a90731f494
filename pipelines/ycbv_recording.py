"""One YCB-Video video as a recording for ``xsection reconstruct`` (the reader itself is :mod:`.ycbv`).

The recording folder is a video folder ``ROOT/data/<seq:04d>`` (``ROOT/classes.txt`` beside ``data/``) or a root
holding exactly one video. Frames are the video's ``<frame:06d>-color.png`` in order; a frame's stem is its colour
image's stem (``000001-color``), the name masks and predictions are paired by.

- depth: ``-depth.png`` / ``factor_depth`` of ``-meta.mat`` (metres);
- labels: ``-label.png``, the class index per pixel (each class appears at most once in a YCB-Video frame, so the
  class index is the instance id);
- camera pose: the world frame of ``xsection fuse --ycbv`` and of the authors' ground-truth voxeliser,
  ``world_from_camera = inverse(rotation_translation_matrix)`` of each frame's meta file (world-to-camera);
- ground truth: the objects of the first frame at ``inverse(rotation_translation_matrix) @ poses[:, :, i]``
  (object-to-camera), with ``models/<class>/textured.obj`` (metres); none when a model is missing.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from xsection_toolkit.dataset_spec.recordings import Frame, Recording, RecordingError
from xsection_toolkit.pipelines.ycbv import YCBVideo, YCBVideoError


def _root_and_video(path: Path) -> tuple[Path, int]:
    if re.fullmatch(r"\d{4}", path.name) and (path.parent.parent / "classes.txt").is_file():
        return path.parent.parent, int(path.name)
    if (path / "classes.txt").is_file() and (path / "data").is_dir():
        videos = sorted(p.name for p in (path / "data").iterdir() if p.is_dir() and re.fullmatch(r"\d{4}", p.name))
        if len(videos) != 1:
            raise RecordingError(f"{path / 'data'}: {len(videos)} videos ({', '.join(videos[:8]) or 'none'}); pass "
                                 "one video folder, e.g. ROOT/data/0048")
        return path, int(videos[0])
    raise RecordingError(f"{path}: not a YCB-Video video: expected ROOT/data/<seq:04d> with ROOT/classes.txt, or a "
                         "root with classes.txt and one video under data/")


def open_ycbv(path: Path, K: np.ndarray | None = None) -> Recording:
    """A YCB-Video video (module docstring) as a :class:`Recording`; ``K`` (3, 3) overrides the meta files'."""
    path = Path(path)
    root, seq = _root_and_video(path)
    try:
        data = YCBVideo(root)
        frame_ids = data.frames(seq)
        if not frame_ids:
            raise RecordingError(f"{root / 'data' / f'{seq:04d}'}: no <frame>-color.png frames (empty recording)")
        first = data.read_frame(seq, frame_ids[0])
    except YCBVideoError as exc:
        raise RecordingError(str(exc)) from None

    def load(i: int) -> Frame:
        try:
            f = data.read_frame(seq, frame_ids[i])
        except YCBVideoError as exc:
            raise RecordingError(str(exc)) from None
        return Frame(f"{frame_ids[i]:06d}-color", f.rgb, f.depth_m, np.array(f.K if K is None else K, np.float64),
                     f.world_from_camera.copy(), f.label.astype(np.int32))

    objects = []
    for i, o in enumerate(first.objects):
        mesh = root / "models" / o.class_name / "textured.obj"
        if not mesh.is_file():
            objects = []
            break
        objects.append({"name": o.class_name, "mesh": str(mesh), "instance": o.class_index,
                        "world_from_object": first.world_from_object(i).tolist(), "mesh_scale": 1.0})
    truth = {"objects": objects, "from_frame": frame_ids[0]} if objects else None
    return Recording(root / "data" / f"{seq:04d}", "ycbv", [f"{f:06d}-color" for f in frame_ids], load, [],
                     has_labels=True, ground_truth=truth)
