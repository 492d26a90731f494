# The sensor-model column of the learning benchmark (`python benchmarks/bench_sensor_learning.py`): the learning
# benchmark's longer set (configs/learning-large.yaml) with the camera 0.5-1.2 m from the object, inside the
# range of every sensor model (Kinect v1 measures nothing nearer than 0.4 m; at the default 0.35 m the nearest
# objects lose most of their depth). The benchmark renders it twice: as it is, and with `sensor: {model: M}`.
name: learning-benchmark-sensor
seed: 0
objects: {type: embedded}
views_per_object: 96
image: {width: 640, height: 480, intrinsics: nyu}
camera: {distance_m: [0.5, 1.2]}
background: {type: procedural, count: 64, holes: true}
crop: {width: 128, height: 96}
render: {samples: 2, denoise: false, region: crop, sampling_pattern: tabulated_sobol, rgb_grid: frame}
samples_per_shard: 48
validation_fraction: 0.1
holdout_objects: [tomato_soup_can, mustard_bottle]
