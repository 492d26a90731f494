"""Blender version differences, in one place (5.0 series first, 4.2 LTS where cheap)."""

from __future__ import annotations

import bpy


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
    image_settings.exr_codec = "NONE"  # read once and deleted: compressing it is time spent for nothing


def set_multilayer_exr(image_settings) -> None:
    """Multilayer float32 EXR holding every pass and AOV, written as one interleaved part.

    The multi-part writer of 5.0.1 fails ("Conflicting attributes found for header ... 'pixelAspectRatio'")
    whenever the pixel aspect is not 1; the interleaved (single-part) writer does not.
    """
    if "media_type" in image_settings.bl_rna.properties:
        image_settings.media_type = "MULTI_LAYER_IMAGE"
    image_settings.file_format = "OPEN_EXR_MULTILAYER"
    image_settings.color_depth = "32"
    image_settings.exr_codec = "NONE"
    image_settings.use_exr_interleave = True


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
    """Hide a light object from camera rays (where this Blender version has the property)."""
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


#: Cycles' sampling_pattern identifier of each lower-case name.
SAMPLING_PATTERNS = {"auto": "AUTOMATIC", "tabulated_sobol": "TABULATED_SOBOL", "blue_noise": "BLUE_NOISE"}


def set_sampling_pattern(cycles, pattern: str, where: str = "render.sampling_pattern") -> None:
    """Cycles' sample sequence by lower-case name (auto | tabulated_sobol | blue_noise).

    5.0.1 lists these three outside the debug UI (the enum is built per call; ``bl_rna`` shows no items), and its
    factory startup scene is versioned to TABULATED_SOBOL. Blue noise came with 4.2: a pattern that this Blender
    lacks raises ``ValueError`` naming ``where``.
    """
    if pattern not in SAMPLING_PATTERNS:
        raise ValueError(f"{where}: unknown sampling pattern {pattern!r}; one of {', '.join(SAMPLING_PATTERNS)}")
    try:
        cycles.sampling_pattern = SAMPLING_PATTERNS[pattern]
    except TypeError as exc:
        raise ValueError(f"{where}: {pattern!r} is not available in Blender {bpy.app.version_string}") from exc


DEVICES = ("auto", "cpu", "cuda", "optix")


def select_device(scene, requested: str, where: str = "render.device") -> dict:
    """Point Cycles at ``requested`` (auto | cpu | cuda | optix); returns {"type", "name"} of what renders.

    ``auto`` takes OptiX, else CUDA, when Cycles sees such a GPU, else the CPU. A named GPU type that Cycles
    does not see raises ``ValueError`` naming ``where``. Devices are chosen through the Cycles add-on's
    preferences (compute_device_type, get_devices, device.use), which 4.2 and 5.0 share.
    """
    if requested not in DEVICES:
        raise ValueError(f"{where}: unknown device {requested!r}; one of {', '.join(DEVICES)}")
    prefs = bpy.context.preferences.addons["cycles"].preferences
    if requested != "cpu":
        seen = {}
        for kind in (("OPTIX", "CUDA") if requested == "auto" else (requested.upper(),)):
            gpus = _gpus_of_type(prefs, kind)
            if gpus:
                prefs.compute_device_type = kind
                for dev in prefs.devices:
                    dev.use = dev.type == kind and dev.id in {g.id for g in gpus}
                scene.cycles.device = "GPU"
                return {"type": kind, "name": ", ".join(g.name for g in gpus)}
            seen[kind] = [f"{d.name} ({d.type})" for d in prefs.devices]
        if requested != "auto":
            listed = "; ".join(seen[requested.upper()]) or "none"
            raise ValueError(f"{where}: {requested!r} asked for, but Cycles sees no {requested.upper()} device "
                             f"(devices seen: {listed}); use 'auto' or 'cpu'")
    scene.cycles.device = "CPU"
    cpus = _gpus_of_type(prefs, "CPU") or []
    return {"type": "CPU", "name": cpus[0].name if cpus else "CPU"}


def _gpus_of_type(prefs, kind: str) -> list:
    """Cycles' devices of ``kind`` (an empty list where this build has no such backend)."""
    try:
        listed = prefs.get_devices_for_type(kind)
    except (TypeError, ValueError):  # the backend does not exist in this build
        return []
    return [d for d in listed if d.type == kind]  # the add-on appends the CPU to a GPU list


def visible_gpus() -> list[str]:
    """"NAME (TYPE)" of every OptiX or CUDA device Cycles sees (empty on a CPU-only machine)."""
    prefs = bpy.context.preferences.addons["cycles"].preferences
    return [f"{d.name} ({d.type})" for kind in ("OPTIX", "CUDA") for d in _gpus_of_type(prefs, kind)]
