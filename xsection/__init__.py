"""X-Section toolkit: thickness-aware RGB-D dataset rendering, training and fusion.

Layers, each using only those below it:

- ``xsection.camera`` and ``dataset_spec``: conventions and on-disk formats (no bpy, no torch).
- ``blender_addon``: the render core, the only place that imports ``bpy``.
- ``pipelines``: sample plans, compositing, cropping, shard writing.
- ``xsection.trainer`` and ``xsection.fusion``: consumers of shards (never Blender).
- ``xsection.cli``: the ``xsection`` command.
"""

__version__ = "0.1.0"
