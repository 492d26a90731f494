"""X-Section toolkit: thickness-aware RGB-D dataset rendering, training and fusion.

One installed root; its layers, each importing only those below it (``ARCHITECTURE.md``):

1. ``xsection_toolkit.dataset_spec`` (folder ``dataset_spec/``) and ``xsection_toolkit.shaders``: conventions
   (camera, crop contract, scene, sequence) and on-disk formats (config, shards). No ``bpy``, no ``torch``.
2. ``xsection_toolkit.blender_addon`` (``blender_addon/``): the render core, the only code that imports ``bpy``.
3. ``xsection_toolkit.pipelines`` (``pipelines/``): sample plans, object and background sources, compositing,
   the shard engine and the dataset pipelines.
4. ``xsection_toolkit.trainer`` and ``xsection_toolkit.fusion``: consumers of shards and arrays (never Blender,
   never the pipelines).
5. ``xsection_toolkit.experiments`` and ``xsection_toolkit.cli``: whole experiments and the ``xsection`` command.
"""

from importlib import metadata as _metadata

try:
    __version__ = _metadata.version("xsection-toolkit")
except _metadata.PackageNotFoundError:  # a source tree on sys.path without an install
    __version__ = "0+unknown"
