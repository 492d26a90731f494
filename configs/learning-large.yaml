# The learning benchmark's longer setting: the same objects, backgrounds and held-out objects as
# configs/learning.yaml, with 4x the views (96 per object, 1,056 crops) at 2 samples per pixel, for the
# CPU run of about an hour (`python benchmarks/bench_learning.py --config configs/learning-large.yaml`).
name: learning-benchmark-large
seed: 0
objects: {type: embedded}
views_per_object: 96
image: {width: 640, height: 480, intrinsics: nyu}
background: {type: procedural, count: 64, holes: true}
crop: {width: 128, height: 96}
render: {samples: 2, denoise: false, region: crop, sampling_pattern: tabulated_sobol, rgb_grid: frame}  # as configs/learning.yaml
samples_per_shard: 48
validation_fraction: 0.1
holdout_objects: [tomato_soup_can, mustard_bottle]
