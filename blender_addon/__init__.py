"""The render core: the only code of the toolkit that imports ``bpy`` (every module here but :mod:`.passes`).

- :mod:`.renderer`: :class:`~.renderer.BlenderRenderer`, one warm Blender session that renders a
  :class:`~xsection_toolkit.dataset_spec.scene.Scene` to RGB, depth, instance ids and thickness.
- :mod:`.passes`: the table of render passes (which render produces each, its decoder, its test reference) and
  the decoding of the render calls' files into arrays; NumPy only, importable and tested without Blender.
- :mod:`.compat`: the Blender version differences, in one shim.
- :mod:`.nodegraph`: instantiates the shader graphs of :mod:`xsection_toolkit.shaders`.
- :mod:`.panel`: the Blender GUI panel, a launcher that runs the ``xsection`` command in a background process
  (it never imports the rest of the toolkit).
"""
