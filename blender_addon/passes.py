"""The render passes as a table, and their decoding from what the render calls wrote (NumPy only, no ``bpy``).

A view is rendered by up to two of three kinds of render call (:data:`RENDERS`):

- ``"rgb"``: the path-traced image with the scene's own lights and materials;
- ``"data"``: the first-exit data render, ``shaders/thickness_nodes.json`` as the material override (depth,
  instance ids and thickness; ``shaders/README.md``);
- ``"hits"``: the all-hits data render, ``shaders/hits_nodes.json``: every surface along the ray through
  shader AOVs (amodal masks, solid intervals). Its hits also give the first-exit encoding bit for bit, so a
  view that needs it makes no ``"data"`` render.

:data:`PASS_TABLE` has one :class:`RenderPass` per pass name of ``dataset_spec.scene.KNOWN_PASSES``: the render
that produces it, the decoder that turns that render's output (:class:`Rendered`) into the pass's arrays, and the
reference the tests compare it with. The renderer renders what the asked-for entries need (:func:`renders_for`)
and decodes each entry with its own decoder. Adding a pass is one entry here (and a ``RenderResult`` field for
its arrays) plus its test.

Nothing here imports ``bpy``: it is imported and tested without Blender (``tests/test_render_passes.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Callable

import numpy as np
import OpenEXR

from xsection_toolkit.shaders import HITS_GRAPH, ID_STRIDE, THICKNESS_GRAPH


@dataclass(frozen=True)
class RenderKind:
    """One kind of render call.

    Attributes
    ----------
    name : str
        ``"rgb"``, ``"data"`` or ``"hits"``.
    graph : Path or None
        Node graph (``shaders/``) rendered as the view layer's material override; None: the scene's materials.
    covers : tuple of str
        Render kinds whose output this one's holds: when it runs they do not, and their passes are decoded from
        this one's output.
    stat : str
        Key of ``RenderResult.stats`` that gets its time in seconds (render call and decoding).
    """

    name: str
    graph: Path | None
    covers: tuple = ()
    stat: str = "data_s"

    @property
    def gives_first_exit(self) -> bool:
        """Whether its output holds the first-exit encoding (``Rendered.data``), which per-object stats read."""
        return self.name == "data" or "data" in self.covers


#: The render kinds in the order a view renders them.
RENDERS = {
    "rgb": RenderKind("rgb", None, stat="rgb_s"),
    "data": RenderKind("data", THICKNESS_GRAPH),
    "hits": RenderKind("hits", HITS_GRAPH, covers=("data",)),
}


@dataclass(frozen=True)
class FirstExit:
    """The first-exit encoding (``shaders/README.md``) unpacked; every array (h, w).

    ``z_entry``, ``z_exit``: float32 planar z in metres (0: none); ``entry_id``, ``exit_id``: int32 object index
    + 1 of the first front face and of the first back face after it (0: none); ``hit``: bool, a front face was
    met first; ``has_exit``: bool, ``hit`` and an exit behind the entry; ``backface_first``: bool, the ray met a
    back face first (open or inside-out mesh, or the camera inside an object).
    """

    z_entry: np.ndarray
    z_exit: np.ndarray
    entry_id: np.ndarray
    exit_id: np.ndarray
    hit: np.ndarray
    has_exit: np.ndarray
    backface_first: np.ndarray


def first_exit(data: np.ndarray) -> FirstExit:
    """Unpack ``data``: (h, w, 4) float32 as the first-exit render writes it (R ``z_entry`` m, G ``z_exit`` m,
    B front id + ``ID_STRIDE`` * exit id, A unused)."""
    z_entry, z_exit, ids = data[..., 0], data[..., 1], np.rint(data[..., 2]).astype(np.int64)
    entry_id = (ids % ID_STRIDE).astype(np.int32)
    exit_id = (ids // ID_STRIDE).astype(np.int32)
    hit = (z_entry > 0) & (entry_id > 0)
    return FirstExit(z_entry, z_exit, entry_id, exit_id, hit, hit & (z_exit > z_entry),
                     (z_entry == 0) & (z_exit > 0))


@dataclass
class Rendered:
    """What a view's render calls gave, read from their files; None where the render that gives it did not run.

    Attributes
    ----------
    rgba : (h, w, 4) float32 or None
        Premultiplied linear RGBA of the RGB render (on the RGB camera's grid when it has one).
    data : (h, w, 4) float32 or None
        The first-exit encoding (:func:`first_exit`): the data render's image, or :func:`hits_to_data` of ``hits``.
    hits : (h, w, M, 3) float32 or None
        Per surface in ray order (planar z m, backfacing 0/1, object index); zeros after the ray's last surface.
    hit_counts : (h, w) int32 or None
        Surfaces the ray met, recorded or not.
    amodal : (N_objects, h, w) uint8 or None
        1 where the ray meets object i anywhere along it.
    n_layers : int
        Solid intervals L per pixel of the ``"layers"`` pass (``render.layers``).
    """

    rgba: np.ndarray | None = None
    data: np.ndarray | None = None
    hits: np.ndarray | None = None
    hit_counts: np.ndarray | None = None
    amodal: np.ndarray | None = None
    n_layers: int = 1

    @cached_property
    def first_exit(self) -> FirstExit:
        """``data`` unpacked once for every pass that reads it."""
        return first_exit(self.data)


@dataclass
class Decoded:
    """A decoder's output: ``arrays`` by ``RenderResult`` attribute name, and what it adds to the result's
    ``stats`` and ``warnings``."""

    arrays: dict
    stats: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)


@dataclass(frozen=True)
class RenderPass:
    """One render pass.

    Attributes
    ----------
    name : str
        Its name in ``render.passes`` (``dataset_spec.scene.KNOWN_PASSES``).
    render : str
        Key of :data:`RENDERS`: the render call that produces it (or one that covers that one).
    decode : callable
        ``decode(rendered: Rendered) -> Decoded``: its arrays from the render's output.
    arrays : tuple of str
        The ``RenderResult`` attributes it fills.
    reference : str
        ``"module:function"`` that the tests compare its arrays with (the ray-cast oracle of
        ``dataset_spec/raycast.py``, or another independent computation).
    tested_in : str
        The test module, relative to the repository root, that makes that comparison.
    per_object : bool
        Its arrays are (N_objects, h, w) rather than (h, w, ...).
    """

    name: str
    render: str
    decode: Callable[[Rendered], Decoded]
    arrays: tuple
    reference: str
    tested_in: str
    per_object: bool = False


# -- decoders ----------------------------------------------------------------------------------------

def decode_rgb(r: Rendered) -> Decoded:
    """``rgb`` (h, w, 3) uint8 straight-alpha sRGB and ``alpha`` (h, w) float32 from ``r.rgba``."""
    rgb, alpha = rgba_to_srgb8(r.rgba)
    return Decoded({"rgb": rgb, "alpha": alpha})


def decode_depth(r: Rendered) -> Decoded:
    """``depth`` (h, w) float32 metres, planar z of the first front face; 0 where none is met first."""
    f = r.first_exit
    return Decoded({"depth": np.where(f.hit, f.z_entry, 0.0).astype(np.float32)})


def decode_instance(r: Rendered) -> Decoded:
    """``instance`` (h, w) int32: object index + 1 of the first front face, 0 background."""
    f = r.first_exit
    return Decoded({"instance": np.where(f.hit, f.entry_id, 0).astype(np.int32)})


def decode_thickness(r: Rendered) -> Decoded:
    """``thickness`` (h, w) float32 metres, ``z_exit - z_entry`` to the first back face; 0 without an exit."""
    f = r.first_exit
    return Decoded({"thickness": np.where(f.has_exit, f.z_exit - f.z_entry, 0.0).astype(np.float32)})


def decode_amodal(r: Rendered) -> Decoded:
    """``amodal`` (N_objects, h, w) uint8 as the all-hits render recorded it."""
    return Decoded({"amodal": r.amodal})


def decode_layers(r: Rendered) -> Decoded:
    """``layers`` (h, w, L, 2) float32 metres (:func:`intervals`), and the pixels whose L-th interval is cut off.

    A pixel is counted (``stats["layers_truncated_px"]``, with a warning) when its ray met more surfaces than were
    recorded and its last recorded interval is still open: the intervals after it are lost.
    """
    layers, unclosed = intervals(r.hits, int(r.n_layers))
    truncated = unclosed & (r.hit_counts > r.hits.shape[2])
    n = int(truncated.sum())
    warnings = [f"{n} pixels met more than {r.hits.shape[2]} surfaces before their interval {int(r.n_layers)} "
                f"closed; its later intervals are 0 there"] if n else []
    return Decoded({"layers": layers}, {"layers_truncated_px": n}, warnings)


_RAYCAST = "xsection_toolkit.dataset_spec.raycast"
_CORE_TESTS, _LAYER_TESTS = "tests/test_render_core.py", "tests/test_render_layers.py"

#: One entry per pass name, in the order their arrays are listed and decoded.
PASS_TABLE = (
    # The RGB image has no oracle: its silhouette is checked against the instance pass and, on a crop's grid,
    # its colour against the frame's image resampled into the crop.
    RenderPass("rgb", "rgb", decode_rgb, ("rgb", "alpha"), "xsection_toolkit.dataset_spec.crop:crop_and_resize",
               _CORE_TESTS),
    RenderPass("depth", "data", decode_depth, ("depth",), f"{_RAYCAST}:raycast", _CORE_TESTS),
    RenderPass("instance", "data", decode_instance, ("instance",), f"{_RAYCAST}:raycast", _CORE_TESTS),
    RenderPass("thickness", "data", decode_thickness, ("thickness",), f"{_RAYCAST}:raycast", _CORE_TESTS),
    # Each object's amodal mask is the ray-cast silhouette of that object alone.
    RenderPass("amodal", "hits", decode_amodal, ("amodal",), f"{_RAYCAST}:raycast", _LAYER_TESTS, per_object=True),
    RenderPass("layers", "hits", decode_layers, ("layers",), f"{_RAYCAST}:raycast_intervals", _LAYER_TESTS),
)
#: The entries by pass name.
BY_NAME = {p.name: p for p in PASS_TABLE}
#: The entry that fills each ``RenderResult`` array, by attribute name, in the table's order.
BY_ARRAY = {a: p for p in PASS_TABLE for a in p.arrays}


def select(names) -> tuple:
    """The :class:`RenderPass` entries of the pass ``names`` (known ones; duplicates once), in table order."""
    wanted = set(names)
    return tuple(p for p in PASS_TABLE if p.name in wanted)


def renders_for(entries) -> tuple:
    """Names of the render kinds that ``entries`` need, in :data:`RENDERS` order, leaving out those that another
    needed kind covers."""
    needed = {p.render for p in entries}
    covered = {c for k in needed for c in RENDERS[k].covers}
    return tuple(k for k in RENDERS if k in needed and k not in covered)


def source(entry: RenderPass, kinds) -> str:
    """The render kind among ``kinds`` (as :func:`renders_for` gave them) that ``entry`` is decoded from."""
    if entry.render in kinds:
        return entry.render
    return next(k for k in kinds if entry.render in RENDERS[k].covers)


# -- the render calls' outputs -----------------------------------------------------------------------

def object_stats(f: FirstExit, n_objects: int) -> list[dict]:
    """Per object i (instance id i + 1) of a view, pixel counts of the first-exit encoding ``f``.

    ``pixels``: it is seen first; ``pixels_without_exit``: of those, no exit behind the entry;
    ``pixels_exit_other_object``: the first exit is another object's back face; ``backface_first_px``: the ray
    met its back face first.
    """
    out = []
    for i in range(n_objects):
        own = f.hit & (f.entry_id == i + 1)
        out.append({"pixels": int(own.sum()), "pixels_without_exit": int((own & ~f.has_exit).sum()),
                    "pixels_exit_other_object": int((own & f.has_exit & (f.exit_id != i + 1)).sum()),
                    "backface_first_px": int((f.backface_first & (f.exit_id == i + 1)).sum())})
    return out


def hits_to_data(hits: np.ndarray) -> np.ndarray:
    """The thickness shader's (h, w, 4) float32 data encoding (``shaders/README.md``) derived from recorded hits.

    ``hits``: (h, w, M, 3) float32 (planar z m, backfacing, object index) per surface in ray order. Channel 0 is
    the first hit's z if it is a front face, channel 1 the first back face's z after it (or the first hit's z
    when that is a back face), channel 2 front id + ID_STRIDE * exit id, as :func:`first_exit` reads them.
    """
    z, back, obj = hits[..., 0], hits[..., 1] > 0.5, np.rint(hits[..., 2]).astype(np.int64)
    valid = z > 0
    front0 = valid[..., 0] & ~back[..., 0]
    exits = valid & back
    first = np.argmax(exits, axis=-1)
    has_exit = np.take_along_axis(exits, first[..., None], -1)[..., 0]
    z_exit = np.where(has_exit, np.take_along_axis(z, first[..., None], -1)[..., 0], 0.0)
    exit_id = np.where(has_exit, np.take_along_axis(obj, first[..., None], -1)[..., 0], 0)
    front_id = np.where(front0, obj[..., 0], 0)
    out = np.zeros((*z.shape[:2], 4), np.float32)
    out[..., 0] = np.where(front0, z[..., 0], 0.0)
    out[..., 1] = z_exit
    out[..., 2] = front_id + ID_STRIDE * exit_id
    return out


def intervals(hits: np.ndarray, n_layers: int) -> tuple[np.ndarray, np.ndarray]:
    """The first ``n_layers`` intervals inside the union of all objects from recorded hits.

    ``hits``: (h, w, M, 3) as :func:`hits_to_data` reads them. A front face raises the ray's inside count, a back
    face lowers it; an interval runs from the hit that raises it from 0 to the hit that lowers it back to 0. A
    back face met outside all matter (open or inside-out mesh) is skipped. Returns ``layers`` (h, w, L, 2)
    float32 metres and ``unclosed`` (h, w) bool: fewer than L intervals were closed and the ray was still inside
    matter after the last recorded hit.
    """
    h, w, m, _ = hits.shape
    layers = np.zeros((h, w, n_layers, 2), np.float32)
    inside = np.zeros((h, w), np.int32)
    found = np.zeros((h, w), np.int64)
    entry = np.zeros((h, w), np.float32)
    rows, cols = np.indices((h, w))
    for k in range(m):
        z, back = hits[..., k, 0], hits[..., k, 1] > 0.5
        valid = z > 0
        opens = valid & ~back & (inside == 0)
        entry = np.where(opens, z, entry)
        closes = valid & back & (inside == 1)
        inside = inside + (valid & ~back) - (valid & back & (inside > 0))
        put = closes & (found < n_layers)
        layers[rows[put], cols[put], found[put], 0] = entry[put]
        layers[rows[put], cols[put], found[put], 1] = z[put]
        found = found + closes
    return layers, (found < n_layers) & (inside > 0)


def hits_from_channels(channels: dict, n_hits: int, n_objects: int, size: tuple) -> tuple:
    """The all-hits render's AOVs (``shaders/hits_nodes.json``) from its multilayer file's ``channels``
    (:func:`read_exr_layers`) of a region of ``size`` (h, w).

    Returns ``hits`` (h, w, n_hits, 3) float32, ``counts`` (h, w) int32 and ``amodal`` (n_objects, h, w) uint8,
    as :class:`Rendered` holds them.
    """
    hits = np.stack([np.stack([channels[f"xs_hit_{k}.{c}"] for c in "RGB"], -1) for k in range(n_hits)], 2)
    counts = np.rint(channels["xs_hits.X"]).astype(np.int32)
    amodal = np.stack([channels[f"xs_amodal_{j + 1}.X"] > 0.5 for j in range(n_objects)]) \
        if n_objects else np.zeros((0, *size), bool)
    return hits, counts, amodal.astype(np.uint8)


def rgba_to_srgb8(rgba: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Premultiplied linear RGBA (h, w, 4) float32 -> (straight-alpha sRGB (h, w, 3) uint8, alpha (h, w) float32).

    The encoding is the Standard view transform's sRGB curve, applied here because EXR stays linear.
    """
    alpha = np.clip(rgba[..., 3], 0.0, 1.0)
    straight = np.where(alpha[..., None] > 1e-6, rgba[..., :3] / np.maximum(alpha[..., None], 1e-6), 0.0)
    lin = np.clip(straight, 0.0, 1.0)
    srgb = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * np.power(lin, 1 / 2.4) - 0.055)
    return np.round(srgb * 255.0).astype(np.uint8), alpha.astype(np.float32)


def read_exr_rgba(path: Path) -> np.ndarray:
    """(h, w, 4) float32 RGBA of the Combined pass of a single-layer EXR, row 0 at the top."""
    with OpenEXR.File(str(path), separate_channels=True) as f:
        channels = f.parts[0].channels
        return np.stack([channels[c].pixels for c in "RGBA"], axis=-1).astype(np.float32)


def read_exr_layers(path: Path) -> dict:
    """{"<pass>.<channel>": (h, w) float32} of a multilayer EXR, without the view layer's name, row 0 at the top."""
    with OpenEXR.File(str(path), separate_channels=True) as f:
        return {name.split(".", 1)[1]: np.asarray(c.pixels, np.float32)
                for part in f.parts for name, c in part.channels.items()}
