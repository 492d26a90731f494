# `xsection scenes` (make scenes): full-frame multi-object scenes of the embedded default objects in the BOP
# layout (dataset_spec/bop.py). Every key outside `scenes` is a synthetic dataset config
# (dataset_spec/config.schema.json); the pipeline sets `clutter` itself (objects rest on a support plane in stable
# poses, footprints apart). The camera ranges draw each view; elevation > 0 keeps it above the plane.
name: embedded-scenes
seed: 0
objects: {type: embedded}
image: {width: 640, height: 480, intrinsics: nyu}
camera: {distance_m: [0.6, 1.0], elevation_deg: [20.0, 60.0], roll_deg: [-10.0, 10.0], center_jitter: 0.1}
object_pose: {random_rotation: false, scale: [1.0, 1.0]}   # BOP poses are rigid: one model per object
background: {type: procedural, count: 8, holes: false}    # or {type: none}: black above the plane
render: {samples: 16, denoise: true, region: full}
scenes:
  num_scenes: 4
  views_per_scene: 5
  scenes_per_chunk: 2          # one engine shard (resumable unit) per chunk
  objects_per_scene: [3, 5]    # the first is placed at the origin, the rest around and in front of it
  split: train_pbr
  depth_scale_mm: 0.1          # depth PNG unit: 0.1 mm, up to 6.5535 m
  extra_scale_mm: 0.05         # thickness/ and back_depth/ PNG unit: 0.05 mm, up to 3.27675 m
