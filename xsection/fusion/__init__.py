"""The fuser: thickness-enhanced TSDF fusion (the paper's Section 3.3), the depth-only baseline (DF), solid
ground-truth voxelisation and the IoU / precision / recall evaluation.

NumPy / SciPy / trimesh, with the CPU fusion kernel compiled by numba; torch (CUDA) is an optional accelerator.
Never imports ``bpy``.

    vol = TSDFVolume(bounds_min, bounds_max, voxel_size, truncation)       # metres, world frame
    vol.integrate(depth_m, K, world_from_camera, thickness_m=None, mask=None, weight=1.0)
    vol.tsdf, vol.weight, vol.occupancy("paper" | "inside"), vol.observed(), vol.classify()
    vol.extract_mesh().export("scene.ply"); vol.save("vol.npz"); TSDFVolume.load("vol.npz")

    gt = voxelize_meshes(meshes, vol.grid, poses)                         # solid, voxel-centre inside test
    occupancy_metrics(vol.occupancy(), gt)                                # IoU / precision / recall
    ev = FusionEvaluator(vol.grid, truncation, gt); ev.add_frame(...)     # DF vs thickness, per frame

Modules: :mod:`~xsection.fusion.volume` (the update rules, documented exactly), :mod:`~xsection.fusion.kernels`
(the compiled CPU kernel), :mod:`~xsection.fusion.groundtruth` (voxelisation, YCB-Video grid),
:mod:`~xsection.fusion.metrics`, :mod:`~xsection.fusion.mesh` (Surface Nets), :mod:`~xsection.fusion.synthetic`
(analytic depth / thickness of spheres, boxes, planes).
"""

from xsection.fusion.groundtruth import (
    voxelize_mesh,
    voxelize_meshes,
    ycbv_grid,
    ycbv_ground_truth,
    ycbv_world_from_camera,
    ycbv_world_from_object,
)
from xsection.fusion.metrics import FusionEvaluator, OccupancyMetrics, occupancy_metrics
from xsection.fusion.volume import (
    FREE,
    OCCUPANCY_RULES,
    OCCUPIED,
    UNKNOWN,
    IntegrationStats,
    OutOfBoundsWarning,
    TSDFVolume,
    VoxelGrid,
    camera_from_world,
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
    "camera_from_world",
]
