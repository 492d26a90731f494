"""Blender version differences, in one place (5.0 series first, 4.2 LTS where cheap)."""

from __future__ import annotations

import bpy

VERSION = tuple(bpy.app.version)


def set_float_exr(image_settings) -> None:
    """Single-layer float32 RGBA EXR output.

    The Combined pass is all the renderer reads. In 5.0.1 the multilayer EXR writer fails ("Error writing
    render result") whenever the pixel aspect is not 1, which fx != fy needs; the single-layer writer works.
    """
    if "media_type" in image_settings.bl_rna.properties:
        image_settings.media_type = "IMAGE"
    image_settings.file_format = "OPEN_EXR"
    image_settings.color_mode = "RGBA"
    image_settings.color_depth = "32"


def new_node_material(name: str):
    """A material with an empty node tree (5.0 always has one; 4.2 needs use_nodes)."""
    mat = bpy.data.materials.new(name)
    if mat.node_tree is None:
        mat.use_nodes = True
    mat.node_tree.nodes.clear()
    return mat


def smooth_by_angle(mesh, angle_rad: float) -> None:
    """Smooth shading with sharp edges above ``angle_rad`` (4.1+ API; flat shading where missing)."""
    if hasattr(mesh, "set_sharp_from_angle"):
        mesh.shade_smooth()
        mesh.set_sharp_from_angle(angle=angle_rad)


def disable_compositing(scene) -> None:
    """Render output straight from the render result (5.0 replaced scene.node_tree by compositing_node_group)."""
    scene.render.use_compositing = False
    scene.render.use_sequencer = False


def light_camera_invisible(light_obj) -> None:
    if hasattr(light_obj, "visible_camera"):
        light_obj.visible_camera = False


def world_background_node(world):
    """The Background node of ``world``'s node tree (created where 4.2 starts without one)."""
    if world.node_tree is None:
        world.use_nodes = True
    nodes = world.node_tree.nodes
    bg = nodes.get("Background")
    if bg is None:
        bg = nodes.new("ShaderNodeBackground")
        out = nodes.get("World Output") or nodes.new("ShaderNodeOutputWorld")
        world.node_tree.links.new(bg.outputs[0], out.inputs["Surface"])
    return bg


DENOISE_GUIDES = {"none": "RGB", "albedo": "RGB_ALBEDO", "albedo_normal": "RGB_ALBEDO_NORMAL"}


def set_denoiser(cycles, quality: str, prefilter: str, guides: str) -> None:
    """OIDN quality (4.1+; ignored where missing), guide prefilter and guide passes, by lower-case name."""
    cycles.denoiser = "OPENIMAGEDENOISE"
    if hasattr(cycles, "denoising_quality"):
        cycles.denoising_quality = quality.upper()
    cycles.denoising_prefilter = prefilter.upper()
    cycles.denoising_input_passes = DENOISE_GUIDES[guides]

