"""The rendered-sequence format that the tabletop pipeline writes and the fusion experiments read.

A sequence is a folder::

    DIR/
      sequence.json          # objects (name, mesh, world_from_object), K, image size, table_instance, ...
      frames/000000.npz ...  # per frame: rgb (H, W, 3) uint8, depth (H, W) float32 m (with the configured
                             # noise and holes), depth_clean (H, W) float32 m (the exact render), instance
                             # (H, W) int32 (0 = background), thickness (H, W) float32 m, K (3, 3) float64,
                             # world_from_camera (4, 4) float64 (OpenCV axes); with layers: L > 1 also
                             # layers (H, W, L, 2) float32 m, planar z: the first L solid intervals
                             # (z_entry, z_exit) along each pixel ray across all objects (the table too),
                             # zeros where there is none
"""

from __future__ import annotations

import json
from pathlib import Path

from xsection_toolkit.dataset_spec.npz import read_npz

FRAMES_DIR = "frames"
DESCRIPTION = "sequence.json"


def frame_path(folder: Path, index: int) -> Path:
    """``folder/frames/<index:06d>.npz``."""
    return Path(folder) / FRAMES_DIR / f"{index:06d}.npz"


def load_frames(folder: Path, limit: int | None = None):
    """Yield dicts of arrays for the frames of a rendered sequence, in order."""
    paths = sorted((Path(folder) / FRAMES_DIR).glob("[0-9]*.npz"))[:limit]
    if not paths:
        raise FileNotFoundError(f"{folder}/frames: no frames (render the sequence first)")
    for p in paths:
        yield read_npz(p, what="frame")


def load_description(folder: Path) -> dict:
    """The parsed ``sequence.json`` of a rendered sequence."""
    path = Path(folder) / DESCRIPTION
    if not path.exists():
        raise FileNotFoundError(f"{path}: missing (render the sequence first)")
    return json.loads(path.read_text())
