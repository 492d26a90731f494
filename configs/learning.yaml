# The learning benchmark's dataset (benchmarks/bench_learning.py, `make bench-learning`): the embedded default
# objects over procedural RGB-D rooms, with two whole objects held out (split "test_objects": a can like the seen
# cans, and the only bottle), so the benchmark measures unseen shapes beside unseen views. 24 views x 11 objects at 4 samples per pixel, no denoising
# (sized to render in about 20 minutes on a shared 2-core machine; raise views_per_object where time allows).
name: learning-benchmark
seed: 0
objects: {type: embedded}
views_per_object: 24
image: {width: 640, height: 480, intrinsics: nyu}
background: {type: procedural, count: 64, holes: true}
crop: {width: 128, height: 96}
render: {samples: 4, denoise: false, region: crop, sampling_pattern: tabulated_sobol, rgb_grid: frame}  # undenoised: pattern and grid left as they were, so rendered sets stay reusable
samples_per_shard: 12
validation_fraction: 0.1
holdout_objects: [tomato_soup_can, mustard_bottle]
