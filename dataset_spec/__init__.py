"""The bottom layer: conventions (camera, crop contract, scene, sequence) and on-disk formats (config, shards).

Imports neither ``bpy`` nor ``torch``, nor any other layer of the toolkit."""
