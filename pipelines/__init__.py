"""The dataset pipelines: sample plans, object and background sources, compositing, the shard engine and the
synthetic, YCB-Video-aligned and tabletop pipelines. Renderers are handed in; nothing here imports ``bpy``."""
