# The embedded default (configs/default.yaml) with clutter: one to three distractor objects of the same set
# around and in front of each target, on a support plane, so that the target is 0-60 % occluded and seen with
# context, as in YCB-Video's tabletop frames. Every sample stores amodal_mask and occluded_fraction beside the
# visible mask, and the distractors' names and poses in params["distractors"]. The crop is the target's whole
# (amodal) silhouette. The camera looks from above the plane (elevation > 0). Clutter costs more than the 30 %
# of throughput that would put it in configs/default.yaml (BENCHMARKS.md, "Clutter throughput": 34 % without
# the plane, 59 % with it), so this documented config turns it on; `make dataset-clutter` renders it.
name: embedded-clutter
seed: 0
objects: {type: embedded}
views_per_object: 10
image: {width: 640, height: 480, intrinsics: nyu}
camera: {elevation_deg: [10.0, 60.0]}
background: {type: procedural, count: 32, holes: true}
crop: {width: 128, height: 96}
render: {samples: 16, denoise: true, region: crop}
samples_per_shard: 25
validation_fraction: 0.1
clutter:
  enabled: true
  distractors: [1, 3]          # per sample, drawn uniformly
  occlusion: [0.0, 0.6]        # occluded fraction of the target (1 - visible / amodal px), measured on the render
  source: same                 # distractors from `objects`; or an object source of their own, e.g. {type: ycb, root: ...}
  support_plane: true          # a table under the target; target and distractors rest on it in stable poses
