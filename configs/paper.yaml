# The paper's synthetic training set: 2000 views of each YCB object over NYU Depth v2 frames, 640x480,
# crops resized to 128x96, 10% of the views held out. Point the two paths at your copies.
name: ycb-nyu-paper
seed: 0
objects: {type: ycb, root: data/ycb}          # <id>_<name>/google_16k/textured.obj (tsdf/ fallback)
views_per_object: 2000
image: {width: 640, height: 480, intrinsics: nyu}
background: {type: nyu, path: data/nyu_depth_v2_labeled.mat, depth_key: depths}
crop: {width: 128, height: 96}
render: {samples: 32, denoise: true, region: crop}
samples_per_shard: 500
validation_fraction: 0.1
