# The embedded default: bundled procedural objects over procedural RGB-D rooms, nothing to download.
# `make dataset` renders this (about a minute on 2 cores). Every key is documented in
# dataset_spec/config.schema.json; omitted keys take the defaults of dataset_spec/config.py.
# Clutter is on: one to three other objects around and in front of each target (0-60 % occluded), which cost
# 13-19 % of the throughput here (BENCHMARKS.md, "Clutter throughput"; the rule is on if <= 30 %). Samples store
# amodal_mask and occluded_fraction too. configs/clutter.yaml adds a support plane (a tabletop; 42-46 %).
name: embedded-default
seed: 0
objects: {type: embedded}
views_per_object: 10
image: {width: 640, height: 480, intrinsics: nyu}
background: {type: procedural, count: 32, holes: true}
crop: {width: 128, height: 96}
render: {samples: 16, denoise: true, region: crop}
samples_per_shard: 25
validation_fraction: 0.1
clutter: {enabled: true, distractors: [1, 3], occlusion: [0.0, 0.6], source: same, support_plane: false}
