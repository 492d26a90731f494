"""Writes Voxlets-layout tabletop scenes for the tests, independently of the toolkit's reader (numpy, cv2, yaml).

Layout written, per scene folder::

    tsdf.dat            float16, little-endian, C order over shape (i slowest): the truncated signed distance (m)
                        of the boxes and the table slab (z < 0), sampled at the voxel centres; NaN deep inside the
                        boxes (the dataset's unobserved interiors)
    tsdf_meta.yaml      shape, R (row-major 9), T, voxelsize, floor_height (slices of the table slab)
    poses/<n:06d>.yaml  id, image, depth_scaling, pose (4x4 camera-to-world), intrinsics (3x3)
    images/<id>.png     16-bit depth, value = depth_m * 65536 / depth_scaling
    images/colour_<id>.png, images/mask_<id>.png (255 = object)

Voxel ``(i, j, k)`` has its centre at ``R @ ((i, j, k) + 0.5) * voxelsize + T`` (world). Depth, thickness and
instances come from the analytic renderer (``fusion.synthetic``); the true thickness is written as predictions
``PRED/<scene>/colour_<id>.npz`` (``thickness`` (H, W) float32 m) for ``eval-voxlets --predictions PRED``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import yaml

from xsection_toolkit.fusion.synthetic import Box, Plane, orbit_poses, render

W, H = 64, 48
K = np.array([[62.0, 0.0, 31.5], [0.0, 62.0, 23.5], [0.0, 0.0, 1.0]])
TRUNCATION = 0.025
VOXEL = 0.006
SHAPE = (50, 44, 30)  # not cubic: a wrong axis order cannot pass
FLOOR = 5  # slices below the table top
DEPTH_SCALING = 4.0
GRID_YAW_DEG = 25.0


def rz(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def scene_boxes(seed: int) -> list[Box]:
    rng = np.random.default_rng(seed)
    out = []
    for x, y in ((-0.05, -0.02), (0.05, 0.03)):
        half = tuple(rng.uniform(0.02, 0.04, 3))
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = rz(rng.uniform(-40, 40)), (x, y, half[2])
        out.append(Box(half, T))
    return out


def grid_frame() -> tuple[np.ndarray, np.ndarray]:
    """R (3, 3) and T (3,): the grid centred over the table's origin, its floor slab below z = 0."""
    R = rz(GRID_YAW_DEG)
    extent = np.array(SHAPE) * VOXEL
    T = np.array([0.0, 0.0, -FLOOR * VOXEL]) - R @ np.array([extent[0] / 2, extent[1] / 2, 0.0])
    return R, T


def _box_sdf(p: np.ndarray, box: Box) -> np.ndarray:
    """Signed distance (m) of (N, 3) world points to a solid box: negative inside."""
    inv = np.linalg.inv(box.world_from_box)
    q = np.abs(p @ inv[:3, :3].T + inv[:3, 3]) - np.asarray(box.half_extents)
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return outside + np.minimum(q.max(axis=1), 0.0)


def write_scene(folder: Path, pred_root: Path | None = None, seed: int = 0, n_frames: int = 2) -> dict:
    """One scene; returns ``{"folder", "boxes", "poses", "frames", "stems", "R", "T", "sdf"}``."""
    folder = Path(folder)
    (folder / "poses").mkdir(parents=True, exist_ok=True)
    (folder / "images").mkdir(parents=True, exist_ok=True)
    boxes = scene_boxes(seed)
    R, T = grid_frame()
    ijk = np.stack(np.meshgrid(*(np.arange(n) for n in SHAPE), indexing="ij"), axis=-1).reshape(-1, 3)
    world = ((ijk + 0.5) * VOXEL) @ R.T + T
    sdf = np.minimum.reduce([world[:, 2]] + [_box_sdf(world, b) for b in boxes])  # table slab: z < 0
    tsdf = np.clip(sdf, -TRUNCATION, TRUNCATION)
    deep = np.min([_box_sdf(world, b) for b in boxes], axis=0) < -0.02
    tsdf[deep] = np.nan
    tsdf.reshape(SHAPE).astype("<f2").tofile(folder / "tsdf.dat")
    (folder / "tsdf_meta.yaml").write_text(yaml.safe_dump({
        "shape": list(SHAPE), "R": R.reshape(-1).tolist(), "T": T.tolist(), "voxelsize": VOXEL,
        "floor_height": FLOOR}))
    poses = orbit_poses([0.0, 0.0, 0.03], 0.5, 8, elevation_deg=45.0, start_deg=30.0 * seed)[:n_frames]
    table = Plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    frames, stems = [], []
    for n, pose in enumerate(poses):
        fid = f"{n:05d}"
        f = render(K, W, H, pose, boxes=boxes, planes=[table])
        frames.append(f)
        units = np.round(f.depth.astype(np.float64) * 65536.0 / DEPTH_SCALING)
        cv2.imwrite(str(folder / "images" / f"{fid}.png"), units.astype(np.uint16))
        shade = np.clip(255 - f.depth * 200, 0, 255).astype(np.uint8)
        cv2.imwrite(str(folder / "images" / f"colour_{fid}.png"), np.repeat(shade[..., None], 3, axis=2))
        objects = (f.instance >= 1) & (f.instance <= len(boxes))
        cv2.imwrite(str(folder / "images" / f"mask_{fid}.png"), np.where(objects, 255, 0).astype(np.uint8))
        (folder / "poses" / f"{n:06d}.yaml").write_text(yaml.safe_dump({
            "id": fid, "image": f"images/{fid}.png", "depth_scaling": DEPTH_SCALING,
            "pose": pose.tolist(), "intrinsics": K.tolist()}))
        stems.append(f"colour_{fid}")
        if pred_root is not None:
            out = Path(pred_root) / folder.name
            out.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(out / f"colour_{fid}.npz", thickness=np.where(objects, f.thickness, 0).astype(np.float32))
    return {"folder": folder, "boxes": boxes, "poses": poses, "frames": frames, "stems": stems, "R": R, "T": T,
            "sdf": sdf.reshape(SHAPE)}


def write_dataset(root: Path, pred_root: Path | None = None, scenes: int = 2, n_frames: int = 2) -> list[dict]:
    """``root/scene_<s>/`` for ``scenes`` scenes, each with other boxes and cameras."""
    return [write_scene(Path(root) / f"scene_{s:02d}", pred_root, seed=s, n_frames=n_frames) for s in range(scenes)]
