"""The fuser: thickness-enhanced TSDF fusion (the paper's Section 3.3), the depth-only baseline (DF), solid
ground-truth voxelisation and the IoU / precision / recall evaluation.

NumPy / SciPy / trimesh, with the fusion kernel compiled for the CPU by numba (the one engine; there is no GPU
engine). Never imports ``bpy``.

    vol = TSDFVolume(bounds_min, bounds_max, voxel_size, truncation)       # metres, world frame
    vol.integrate(depth_m, K, world_from_camera, thickness_m=None, mask=None, weight=1.0)
    vol.tsdf, vol.weight, vol.occupancy("paper" | "inside"), vol.observed(), vol.classify()
    vol.extract_mesh().export("scene.ply"); vol.save("vol.npz"); TSDFVolume.load("vol.npz")

    gt = voxelize_meshes(meshes, vol.grid, poses)                         # solid, voxel-centre inside test
    occupancy_metrics(vol.occupancy(), gt)                                # IoU / precision / recall
    ev = FusionEvaluator(vol.grid, truncation, gt); ev.add_frame(...)     # DF vs thickness, per frame

Modules, in layers (each imports only modules listed before it): :mod:`~xsection_toolkit.fusion.grid`
(:class:`VoxelGrid`, the rigid pose inverse), :mod:`~xsection_toolkit.fusion.kernels` (the compiled CPU kernel),
:mod:`~xsection_toolkit.fusion.engine` (its dispatch: frame placement, worker threads, ``device`` selection),
:mod:`~xsection_toolkit.fusion.mesh` (Surface Nets), :mod:`~xsection_toolkit.fusion.volume` (:class:`TSDFVolume`:
the update rules, documented exactly, input checks, queries, save / load),
:mod:`~xsection_toolkit.fusion.groundtruth` (voxelisation, YCB-Video grid), :mod:`~xsection_toolkit.fusion.metrics`,
:mod:`~xsection_toolkit.fusion.synthetic` (analytic depth / thickness of spheres, boxes, planes).
"""

from xsection_toolkit.fusion.grid import VoxelGrid
from xsection_toolkit.fusion.groundtruth import (
    voxelize_mesh,
    voxelize_meshes,
    ycbv_grid,
    ycbv_ground_truth,
    ycbv_world_from_camera,
    ycbv_world_from_object,
)
from xsection_toolkit.fusion.metrics import FusionEvaluator, OccupancyMetrics, occupancy_metrics
from xsection_toolkit.fusion.volume import (
    FREE,
    OCCUPANCY_RULES,
    OCCUPIED,
    UNKNOWN,
    IntegrationStats,
    OutOfBoundsWarning,
    TSDFVolume,
)

__all__ = [
    "FusionEvaluator",
    "OccupancyMetrics",
    "occupancy_metrics",
    "voxelize_mesh",
    "voxelize_meshes",
    "ycbv_grid",
    "ycbv_ground_truth",
    "ycbv_world_from_camera",
    "ycbv_world_from_object",
    "FREE",
    "OCCUPANCY_RULES",
    "OCCUPIED",
    "UNKNOWN",
    "IntegrationStats",
    "OutOfBoundsWarning",
    "TSDFVolume",
    "VoxelGrid",
]
