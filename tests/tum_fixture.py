"""Writes TUM RGB-D folders for the tests, independently of the toolkit's reader (plain numpy, cv2 and strings).

Layout written: ``rgb.txt``, ``depth.txt`` (``timestamp filename``), ``groundtruth.txt`` (``timestamp tx ty tz qx
qy qz qw``, camera-to-world), ``rgb/<t>.png`` (8-bit), ``depth/<t>.png`` (16-bit, 5000 per metre). Masks and
thickness predictions for ``xsection reconstruct`` go to folders of their own, named by the RGB image's stem.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

HEADER = "# written by tests/tum_fixture.py\n# timestamp filename\n"


def quaternion_xyzw(R) -> tuple[float, float, float, float]:
    """(qx, qy, qz, qw) of a rotation matrix (Shepperd's method), qw >= 0."""
    R = np.asarray(R, np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        w, x, y, z = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        w, x, y, z = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        w, x, y, z = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s
    q = np.array([x, y, z, w]) * (1 if w >= 0 else -1)
    return tuple(float(c) for c in q)


def stem_of(t: float) -> str:
    return f"{t:.6f}"


def write_tum(folder: Path, depths, rgbs, depth_times, rgb_times, gt_times, gt_poses, w_first: bool = False,
              with_groundtruth: bool = True) -> list[str]:
    """Write a TUM folder; returns the RGB stems in rgb.txt order. ``rgbs`` entries may be None (a grey image)."""
    folder = Path(folder)
    (folder / "rgb").mkdir(parents=True, exist_ok=True)
    (folder / "depth").mkdir(parents=True, exist_ok=True)
    rgb_lines, depth_lines, stems = [HEADER], [HEADER], []
    for t, rgb, depth in zip(rgb_times, rgbs, depths):
        img = np.full((*depth.shape, 3), 128, np.uint8) if rgb is None else rgb
        cv2.imwrite(str(folder / "rgb" / f"{stem_of(t)}.png"), img[..., ::-1])
        rgb_lines.append(f"{t:.6f} rgb/{stem_of(t)}.png\n")
        stems.append(stem_of(t))
    for t, depth in zip(depth_times, depths):
        raw = np.round(np.asarray(depth, np.float64) * 5000.0).astype(np.uint16)
        cv2.imwrite(str(folder / "depth" / f"{stem_of(t)}.png"), raw)
        depth_lines.append(f"{t:.6f} depth/{stem_of(t)}.png\n")
    (folder / "rgb.txt").write_text("".join(rgb_lines))
    (folder / "depth.txt").write_text("".join(depth_lines))
    if with_groundtruth:
        lines = ["# ground truth trajectory\n# timestamp tx ty tz qx qy qz qw\n"]
        for t, T in zip(gt_times, gt_poses):
            qx, qy, qz, qw = quaternion_xyzw(np.asarray(T)[:3, :3])
            q = (qw, qx, qy, qz) if w_first else (qx, qy, qz, qw)
            tx, ty, tz = np.asarray(T)[:3, 3]
            lines.append(f"{t:.6f} {tx:.6f} {ty:.6f} {tz:.6f} " + " ".join(f"{c:.8f}" for c in q) + "\n")
        (folder / "groundtruth.txt").write_text("".join(lines))
    return stems


def write_masks(folder: Path, stems, labels, bits: int = 16) -> None:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for stem, lab in zip(stems, labels):
        cv2.imwrite(str(folder / f"{stem}.png"), np.asarray(lab).astype(np.uint16 if bits == 16 else np.uint8))


def write_predictions(folder: Path, stems, thicknesses) -> None:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for stem, t in zip(stems, thicknesses):
        np.savez_compressed(folder / f"{stem}.npz", thickness=np.asarray(t, np.float32))


def sequence_to_tum(seq: Path, out: Path, seed: int = 0, start: float = 1305031102.0, period: float = 0.1,
                    gt_period: float = 0.023) -> dict:
    """A rendered tabletop sequence as a TUM folder with masks (table = 0) and its true thickness as predictions.

    Depth of frame i at ``start + i * period``; its RGB up to 8 ms earlier or later; ground truth every
    ``gt_period`` s (another rate, another phase) on the camera's orbit: the orbit angle is linear in time and
    the camera looks at the orbit's target, so every sample is an exact pose, and only interpolation gives the
    frames' own. Returns ``{"tum", "masks", "predictions", "stems", "K", "poses", "description"}``.
    """
    from xsection_toolkit.dataset_spec.camera import look_at

    seq, out = Path(seq), Path(out)
    description = json.loads((seq / "sequence.json").read_text())
    table = description["table_instance"]
    frames = []
    for p in sorted((seq / "frames").glob("*.npz")):
        with np.load(p) as z:
            frames.append({k: z[k] for k in z.files})
    rng = np.random.default_rng(seed)
    n = len(frames)
    depth_times = start + period * np.arange(n)
    rgb_times = depth_times + rng.uniform(-0.008, 0.008, n)
    poses = np.stack([f["world_from_camera"] for f in frames])
    eyes = poses[:, :3, 3]
    angles = np.unwrap(np.arctan2(eyes[:, 1], eyes[:, 0]))
    radius, height = float(np.hypot(*eyes[0, :2])), float(eyes[0, 2])
    target = [0.0, 0.0, 0.05]  # the tabletop orbit's look-at point
    gt_times = np.arange(start - 0.05 + 0.0071, depth_times[-1] + 0.05, gt_period)
    gt_poses = []
    for t in gt_times:
        a = angles[0] + (angles[-1] - angles[0]) * (t - start) / (period * (n - 1))
        gt_poses.append(look_at([radius * np.cos(a), radius * np.sin(a), height], target))
    labels = [np.where(f["instance"] == table, 0, f["instance"]) for f in frames]
    shade = [np.repeat(np.clip(255 - f["depth"] * 150, 0, 255).astype(np.uint8)[..., None], 3, axis=2) for f in frames]
    stems = write_tum(out / "tum", [f["depth"] for f in frames], [f.get("rgb", s) for f, s in zip(frames, shade)],
                      depth_times, rgb_times, gt_times, gt_poses)
    write_masks(out / "masks", stems, labels)
    write_predictions(out / "predictions", stems, [np.where(lab > 0, f["thickness"], 0) for f, lab in zip(frames, labels)])
    return {"tum": out / "tum", "masks": out / "masks", "predictions": out / "predictions", "stems": stems,
            "K": frames[0]["K"], "poses": poses, "description": description}
