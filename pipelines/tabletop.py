"""Tabletop sequences for fusion experiments: embedded objects on a table, a camera orbit, ground truth per frame.

Each frame is rendered with the render core (RGB, depth, instance ids, thickness, and with ``layers: L > 1``
the first L solid intervals per pixel) and stored as ``frames/<i:06d>.npz`` (keys ``rgb``, ``depth``,
``depth_clean``, ``instance``, ``thickness``, ``K``, ``world_from_camera``, ``layers``); ``sequence.json`` lists the objects with their meshes and poses (for the solid
ground-truth voxelisation) and which instance id is the table (``table_instance``), so fusion can be restricted
to the objects as in the paper's evaluation. Optional Kinect-like depth noise and holes go into ``depth``;
``depth_clean`` keeps the exact render.
"""

from __future__ import annotations

import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from xsection_toolkit.dataset_spec import sequence
from xsection_toolkit.dataset_spec.camera import YCBV_K_0000_0059, PinholeCamera, look_at, scale_intrinsics
from xsection_toolkit.dataset_spec.files import atomic_write
from xsection_toolkit.dataset_spec.scene import LightSpec, ObjectSpec, RenderSettings, Scene
from xsection_toolkit.dataset_spec.shards import write_json_atomic
from xsection_toolkit.pipelines.compose import corrupt_depth

SLOTS = ((-0.12, -0.06), (0.10, -0.08), (0.0, 0.10), (-0.16, 0.12), (0.17, 0.08), (0.02, -0.18))


@dataclass
class TabletopConfig:
    """A tabletop sequence: embedded objects on a table seen from a camera orbit.

    Attributes
    ----------
    objects : tuple of str
        Embedded object names, one per table slot (at most six).
    frames : int
        Frames on the orbit.
    width, height : int
        Image size in pixels (YCB-Video intrinsics scaled by ``width / 640``).
    radius_m, height_m : float
        Orbit radius around the table centre and camera height above the table top, metres.
    arc_deg : float
        Orbit arc in degrees, from a seeded random start angle.
    samples : int
        RGB samples per pixel.
    seed : int
        Object yaws, orbit start and render seeds (frame ``i`` renders with ``seed + i``).
    depth_noise_m : float
        Depth noise standard deviation at 1 m, metres (0: clean depth).
    hole_fraction : float
        Fraction of silhouette-edge pixels that lose their depth, in [0, 1].
    render_rgb : bool
        Render the RGB pass too (False: depth, instance and thickness only).
    slots : tuple of (x, y) or None
        Table positions (metres, world frame) of the objects, one per object; None: the fixed ``SLOTS``. Close
        positions give clutter (objects occluding each other over the orbit); footprints (each object's largest
        horizontal distance from its origin) may not overlap.
    layers : int
        Solid intervals per pixel (``render.layers``); L > 1 also stores ``layers`` (H, W, L, 2) per frame, the
        first L intervals along each ray across all objects and the table (for multi-layer fusion).
    """

    objects: tuple = ("master_chef_can", "cracker_box", "bowl", "mustard_bottle")
    frames: int = 50  # the paper fuses the first 50 frames of each sequence
    width: int = 640
    height: int = 480
    radius_m: float = 0.75
    height_m: float = 0.45
    arc_deg: float = 180.0
    samples: int = 8
    seed: int = 0
    depth_noise_m: float = 0.0
    hole_fraction: float = 0.0
    render_rgb: bool = True
    slots: tuple | None = None
    layers: int = 1


def _table_mesh(folder: Path) -> Path:
    import trimesh

    path = folder / "table.ply"
    if not path.exists():
        trimesh.creation.box(extents=(1.2, 0.9, 0.04)).export(path)
    return path


def _check_footprints(models, slots) -> None:
    """ValueError naming the first two objects whose footprint discs (any yaw) at ``slots`` overlap."""
    import trimesh

    radii = [float(np.linalg.norm(trimesh.load(m.mesh_path, force="mesh").vertices[:, :2], axis=1).max())
             for m in models]
    for i in range(len(models)):
        for j in range(i):
            gap = float(np.hypot(slots[i][0] - slots[j][0], slots[i][1] - slots[j][1])) - radii[i] - radii[j]
            if gap < 0:
                raise ValueError(f"slots: {models[j].name} at {slots[j]} and {models[i].name} at {slots[i]} may "
                                 f"intersect (footprints overlap by {-gap * 1000:.1f} mm); move them apart")


def sequence_scenes(config: TabletopConfig, folder: Path) -> tuple[list[Scene], dict]:
    """The per-frame scenes and the sequence description (objects, poses, table id)."""
    from xsection_toolkit.pipelines.objects import embedded_objects

    models = {m.name: m for m in embedded_objects()}
    missing = [n for n in config.objects if n not in models]
    if missing:
        raise ValueError(f"tabletop objects {missing} are not embedded objects; choose from {sorted(models)}")
    slots = SLOTS if config.slots is None else tuple(tuple(float(c) for c in xy) for xy in config.slots)
    if isinstance(config.layers, bool) or not isinstance(config.layers, (int, np.integer)) or config.layers < 1:
        raise ValueError(f"layers: must be an integer >= 1, got {config.layers!r}")
    if config.slots is not None:
        if len(slots) != len(config.objects) or any(len(xy) != 2 for xy in slots):
            raise ValueError(f"slots: expected one (x, y) per object ({len(config.objects)}), got {config.slots!r}")
        _check_footprints([models[n] for n in config.objects], slots)
    elif len(config.objects) > len(SLOTS):
        raise ValueError(f"at most {len(SLOTS)} objects fit on the table")
    rng = np.random.default_rng(config.seed)
    objects, described = [], []
    for name, (x, y) in zip(config.objects, slots):
        m = models[name]
        yaw = rng.uniform(0, 2 * np.pi)
        T = np.eye(4)
        T[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
        T[:3, 3] = (x, y, m.extent_m[2] / 2 + 1e-4)
        objects.append(ObjectSpec(m.mesh_path, T, name, m.texture_path,
                                  {"roughness": 0.6, "value_scale": 1.0}))
        described.append({"name": name, "mesh": str(m.mesh_path), "world_from_object": T.tolist(),
                          "instance": len(objects)})
    table_T = np.eye(4)
    table_T[2, 3] = -0.02
    objects.append(ObjectSpec(_table_mesh(folder), table_T, "table", None, {"color": (0.55, 0.45, 0.35), "roughness": 0.8}))
    K = scale_intrinsics(np.array(YCBV_K_0000_0059), config.width / 640)
    camera = PinholeCamera(K, config.width, config.height)
    lights = [LightSpec(np.array([0.6, -0.5, 1.2]), "point", (1.0, 0.97, 0.9), 120.0, 0.2),
              LightSpec(np.array([-0.7, 0.4, 1.0]), "point", (0.9, 0.95, 1.0), 60.0, 0.2)]
    scenes = []
    start = rng.uniform(0, 2 * np.pi)
    for i in range(config.frames):
        a = start + np.radians(config.arc_deg) * i / max(config.frames - 1, 1)
        eye = [config.radius_m * np.cos(a), config.radius_m * np.sin(a), config.height_m]
        passes = ("rgb", "depth", "instance", "thickness") if config.render_rgb else ("depth", "instance", "thickness")
        scenes.append(Scene(camera, look_at(eye, [0.0, 0.0, 0.05]), objects, lights,
                            RenderSettings(samples=config.samples, seed=config.seed + i, denoise=True, passes=passes,
                                           layers=int(config.layers)),
                            source=f"tabletop frame {i}"))
    description = {"config": asdict(config), "K": K.tolist(), "width": config.width, "height": config.height,
                   "objects": described, "table_instance": len(objects),
                   "table": {"mesh": str(_table_mesh(folder)), "world_from_object": table_T.tolist()}}
    return scenes, description


def render_sequence(config: TabletopConfig, out: Path, progress: bool = True, renderer=None) -> Path:
    """Render every frame into ``out`` (skipping frames already there) with ``renderer`` (default: a session
    opened for the call); returns ``out``."""
    from xsection_toolkit.blender_addon.renderer import session

    with session(renderer) as renderer:
        return _render_frames(config, Path(out), progress, renderer)


def _render_frames(config: TabletopConfig, out: Path, progress: bool, renderer) -> Path:
    from tqdm import tqdm

    out = Path(out)
    (out / sequence.FRAMES_DIR).mkdir(parents=True, exist_ok=True)
    scenes, description = sequence_scenes(config, out)
    for i, scene in enumerate(tqdm(scenes, unit="frame", disable=not progress, file=sys.stderr, desc="tabletop")):
        path = sequence.frame_path(out, i)
        if path.exists():
            continue
        r = renderer.render(scene)
        depth = r.depth
        if config.depth_noise_m > 0 or config.hole_fraction > 0:
            depth = corrupt_depth(depth, r.instance > 0, np.random.default_rng([config.seed, i]),
                                  config.depth_noise_m, config.hole_fraction)
        arrays = {"depth": depth, "depth_clean": r.depth, "instance": r.instance, "thickness": r.thickness,
                  "K": scene.camera.K, "world_from_camera": scene.world_from_camera}
        if r.rgb is not None:
            arrays["rgb"] = r.rgb
        if config.layers > 1:
            arrays["layers"] = r.layers
        with atomic_write(path, keep_suffix=True) as tmp:  # savez appends ".npz" to a name without it
            np.savez_compressed(tmp, **arrays)
    write_json_atomic(out / sequence.DESCRIPTION, description)
    return out


def cli_add_arguments(p) -> None:
    """Add the ``xsection tabletop`` options to the argparse parser ``p``."""
    d = TabletopConfig()
    p.add_argument("--out", required=True, help="sequence folder (frames/*.npz, sequence.json)")
    p.add_argument("--objects", nargs="+", default=list(d.objects), help=f"embedded objects (default {' '.join(d.objects)})")
    p.add_argument("--frames", type=int, default=d.frames, help=f"frames on the orbit (default {d.frames})")
    p.add_argument("--width", type=int, default=d.width)
    p.add_argument("--height", type=int, default=d.height)
    p.add_argument("--arc-deg", type=float, default=d.arc_deg, help="orbit arc in degrees")
    p.add_argument("--samples", type=int, default=d.samples, help="RGB samples per pixel")
    p.add_argument("--no-rgb", action="store_true", help="data passes only (faster)")
    p.add_argument("--depth-noise", type=float, default=0.0, help="depth noise std at 1 m (metres)")
    p.add_argument("--holes", type=float, default=0.0, help="fraction of silhouette-edge pixels that lose depth")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--layers", type=int, default=1,
                   help="solid intervals per pixel to store as 'layers' (default 1: none stored)")
    p.add_argument("--slots", type=float, nargs="+", metavar="X Y",
                   help="table positions x1 y1 x2 y2 ... (metres), one pair per object (default: the fixed slots)")
    p.add_argument("--quiet", action="store_true")


def cli_run(args) -> int:
    """Run ``xsection tabletop`` with parsed ``args``; returns the exit status."""
    cfg = TabletopConfig(tuple(args.objects), args.frames, args.width, args.height, arc_deg=args.arc_deg,
                         samples=args.samples, seed=args.seed, depth_noise_m=args.depth_noise,
                         hole_fraction=args.holes, render_rgb=not args.no_rgb, layers=args.layers,
                         slots=_pairs(args.slots))
    out = render_sequence(cfg, Path(args.out), progress=not args.quiet)
    print(f"wrote {out}: {args.frames} frames and sequence.json")
    return 0


def _pairs(values):
    """``[x1, y1, x2, y2, ...]`` -> ``((x1, y1), ...)``; None stays None."""
    if values is None:
        return None
    if len(values) % 2:
        raise ValueError(f"--slots: expected x y pairs, got {len(values)} numbers")
    return tuple(zip(values[::2], values[1::2]))
