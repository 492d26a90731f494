# The embedded default: bundled procedural objects over procedural RGB-D rooms, nothing to download.
# `make dataset` renders this (about a minute on 2 cores). Every key is documented in
# dataset_spec/config.schema.json; omitted keys take the defaults of dataset_spec/config.py.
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
