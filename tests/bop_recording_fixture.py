"""Writes small BOP scenes for the reconstruct tests, independently of the toolkit's BOP code (json, cv2, trimesh).

Boxes stand on a table (z = 0 world plane, not an annotated object) and are seen by a camera on an orbit; depth,
thickness and instance ids come from the analytic renderer (``fusion.synthetic``). Written, per the bop_toolkit
format: ``scene_camera.json`` (``cam_K`` row-major, ``depth_scale`` mm per unit, ``cam_R_w2c`` row-major and
``cam_t_w2c`` in mm), ``scene_gt.json`` (``cam_R_m2c``, ``cam_t_m2c`` mm, ``obj_id``), ``rgb/<im:06d>.png``,
``depth/<im:06d>.png`` (16-bit, depth_mm / depth_scale), ``mask_visib/<im:06d>_<k:06d>.png`` (0 / 255) and
``ROOT/models/obj_<id:06d>.ply`` in millimetres. Thickness (metres) goes to ``predictions/<im:06d>.npz``.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from xsection_toolkit.fusion.synthetic import Box, Plane, orbit_poses, render

W, H = 80, 60
K = np.array([[75.0, 0.0, 39.5], [0.0, 75.0, 29.5], [0.0, 0.0, 1.0]])
#: (half extents m, centre xy m, yaw deg, obj_id) of the boxes on the table.
BOXES = (((0.05, 0.03, 0.04), (-0.06, 0.0), 20.0, 3), ((0.03, 0.03, 0.06), (0.07, 0.03), -10.0, 7))


def rz(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])


def boxes() -> list[Box]:
    out = []
    for half, (x, y), yaw, _ in BOXES:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = rz(yaw), (x, y, half[2])
        out.append(Box(half, T))
    return out


def write_bop_scene(root: Path, n_views: int = 6, depth_scale: float = 0.1, split: str = "test",
                    scene_id: int = 0, with_world_pose: bool = True) -> dict:
    """Write ``root/models/`` and ``root/<split>/<scene_id:06d>/``; returns what was written:
    ``{"scene", "root", "poses" (world_from_camera per view), "frames" (synthetic.Frame per view), "stems",
    "predictions", "boxes"}``."""
    import trimesh

    root = Path(root)
    scene = root / split / f"{scene_id:06d}"
    for sub in ("rgb", "depth", "mask_visib"):
        (scene / sub).mkdir(parents=True, exist_ok=True)
    (root / "models").mkdir(parents=True, exist_ok=True)
    (root / "predictions").mkdir(parents=True, exist_ok=True)
    bx = boxes()
    for b, (_, _, _, obj_id) in zip(bx, BOXES):
        mesh = trimesh.creation.box(extents=[2000.0 * h for h in b.half_extents])  # mm, centred on the box frame
        mesh.export(root / "models" / f"obj_{obj_id:06d}.ply")
    poses = orbit_poses([0.0, 0.0, 0.04], 0.55, n_views * 3, elevation_deg=40.0)[:n_views]
    table = Plane((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    cameras, gts, frames, stems = {}, {}, [], []
    for im, T in enumerate(poses):
        f = render(K, W, H, T, boxes=bx, planes=[table])
        frames.append(f)
        stem = f"{im:06d}"
        stems.append(stem)
        cam_from_world = np.linalg.inv(T)
        entry = {"cam_K": K.reshape(-1).tolist(), "depth_scale": depth_scale}
        if with_world_pose:
            entry["cam_R_w2c"] = cam_from_world[:3, :3].reshape(-1).tolist()
            entry["cam_t_w2c"] = (cam_from_world[:3, 3] * 1000.0).tolist()
        cameras[str(im)] = entry
        gts[str(im)] = []
        for k, (b, (_, _, _, obj_id)) in enumerate(zip(bx, BOXES)):
            m2c = cam_from_world @ b.world_from_box
            gts[str(im)].append({"cam_R_m2c": m2c[:3, :3].reshape(-1).tolist(),
                                 "cam_t_m2c": (m2c[:3, 3] * 1000.0).tolist(), "obj_id": obj_id})
            # Renderer instance k + 1 is box k (boxes before planes).
            cv2.imwrite(str(scene / "mask_visib" / f"{stem}_{k:06d}.png"),
                        np.where(f.instance == k + 1, 255, 0).astype(np.uint8))
        depth_units = np.round(f.depth.astype(np.float64) * 1000.0 / depth_scale)
        assert depth_units.max() < 65536, "depth does not fit 16 bits at this depth_scale"
        cv2.imwrite(str(scene / "depth" / f"{stem}.png"), depth_units.astype(np.uint16))
        shade = np.clip(255 - f.depth * 200, 0, 255).astype(np.uint8)
        cv2.imwrite(str(scene / "rgb" / f"{stem}.png"), np.repeat(shade[..., None], 3, axis=2))
        objects = (f.instance >= 1) & (f.instance <= len(bx))
        np.savez_compressed(root / "predictions" / f"{stem}.npz",
                            thickness=np.where(objects, f.thickness, 0).astype(np.float32))
    (scene / "scene_camera.json").write_text(json.dumps(cameras, indent=1))
    (scene / "scene_gt.json").write_text(json.dumps(gts, indent=1))
    return {"scene": scene, "root": root, "poses": poses, "frames": frames, "stems": stems,
            "predictions": root / "predictions", "boxes": bx}
