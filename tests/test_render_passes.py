"""The table of render passes and its decoders, on small hand-made render outputs (no Blender).

The decoders are checked here against values worked out by hand; the render tests (``tests/test_render_core.py``,
``tests/test_render_layers.py``) check the whole route, Cycles included, against each entry's reference.
"""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import OpenEXR
import pytest

from xsection_toolkit.blender_addon.passes import (
    BY_ARRAY,
    BY_NAME,
    PASS_TABLE,
    RENDERS,
    Rendered,
    first_exit,
    hits_from_channels,
    hits_to_data,
    intervals,
    object_stats,
    read_exr_layers,
    read_exr_rgba,
    renders_for,
    rgba_to_srgb8,
    select,
    source,
)
from xsection_toolkit.dataset_spec.scene import EXTRA_PASSES, KNOWN_PASSES, PASSES
from xsection_toolkit.shaders import ID_STRIDE

ROOT = Path(__file__).resolve().parents[1]


# -- the table ---------------------------------------------------------------------------------------

def test_every_known_pass_has_exactly_one_entry_and_every_entry_is_a_known_pass():
    names = Counter(p.name for p in PASS_TABLE)
    assert all(n == 1 for n in names.values()), f"passes with more than one entry: {names}"
    assert set(names) == set(KNOWN_PASSES), f"table {sorted(names)} != known {sorted(KNOWN_PASSES)}"
    assert set(PASSES) | set(EXTRA_PASSES) == set(BY_NAME)


def test_every_entry_names_a_render_its_graph_and_its_arrays():
    for p in PASS_TABLE:
        kind = RENDERS[p.render]
        assert kind.graph is None or kind.graph.is_file(), f"{p.name}: node graph {kind.graph} is missing"
        assert callable(p.decode), p.name
    assert RENDERS["rgb"].graph is None  # the scene's own materials
    assert RENDERS["data"].graph.name == "thickness_nodes.json" and RENDERS["hits"].graph.name == "hits_nodes.json"
    arrays = [a for p in PASS_TABLE for a in p.arrays]
    assert len(arrays) == len(set(arrays)) == len(BY_ARRAY), "two entries fill the same array"


def test_every_entry_names_an_existing_reference_that_its_test_uses():
    for p in PASS_TABLE:
        module, _, name = p.reference.partition(":")
        ref = getattr(importlib.import_module(module), name, None)
        assert callable(ref), f"{p.name}: reference {p.reference} does not exist"
        test = ROOT / p.tested_in
        assert test.is_file(), f"{p.name}: {p.tested_in} is missing"
        assert f"{name}(" in test.read_text(), f"{p.name}: {p.tested_in} never calls {name}"


def test_every_array_of_the_table_is_a_render_result_field():
    tree = ast.parse((ROOT / "blender_addon" / "renderer.py").read_text())
    result = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "RenderResult")
    fields = {n.target.id for n in result.body if isinstance(n, ast.AnnAssign)}
    assert set(BY_ARRAY) <= fields, f"RenderResult lacks {sorted(set(BY_ARRAY) - fields)}"


def test_the_passes_module_imports_without_blender():
    code = ("import sys; import xsection_toolkit.blender_addon.passes; "
            "assert not {'bpy', 'mathutils'} & set(sys.modules), sorted(m for m in sys.modules if 'bpy' in m)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


@pytest.mark.parametrize("names, kinds", [
    (("depth",), ("data",)),
    (PASSES, ("rgb", "data")),
    (("rgb",), ("rgb",)),
    (("depth", "amodal"), ("hits",)),  # the all-hits render covers the first-exit one: one data render
    (("layers",), ("hits",)),
    (("thickness", "rgb", "layers", "amodal"), ("rgb", "hits")),
])
def test_renders_for_makes_each_render_once_and_no_covered_one(names, kinds):
    entries = select(names)
    assert renders_for(entries) == kinds
    for p in entries:
        assert source(p, kinds) in kinds


def test_select_keeps_table_order_and_drops_duplicates():
    assert [p.name for p in select(("layers", "depth", "rgb", "depth"))] == ["rgb", "depth", "layers"]


# -- first-exit encoding -----------------------------------------------------------------------------

def data_pixels(*pixels):
    """(1, n, 4) float32 first-exit encoding of (z_entry, z_exit, entry id, exit id) per pixel."""
    return np.array([[(z0, z1, a + ID_STRIDE * b, 0.0) for z0, z1, a, b in pixels]], np.float32)


DATA = data_pixels(
    (1.0, 1.3, 1, 1),  # a closed object: entry then its own exit
    (0.0, 0.0, 0, 0),  # background
    (1.2, 0.0, 2, 0),  # a front face without an exit behind it (open mesh)
    (0.0, 0.8, 0, 1),  # a back face first: the shader writes only its exit
    (1.0, 1.5, 1, 2),  # entering object 1, leaving through object 2's back face
)


def test_data_decoders_give_depth_instance_and_thickness():
    r = Rendered(data=DATA)
    depth = BY_NAME["depth"].decode(r).arrays["depth"]
    instance = BY_NAME["instance"].decode(r).arrays["instance"]
    thickness = BY_NAME["thickness"].decode(r).arrays["thickness"]
    assert depth.dtype == np.float32 and instance.dtype == np.int32 and thickness.dtype == np.float32
    assert depth.shape == instance.shape == thickness.shape == (1, 5)
    np.testing.assert_array_equal(depth[0], np.float32([1.0, 0.0, 1.2, 0.0, 1.0]))
    np.testing.assert_array_equal(instance[0], [1, 0, 2, 0, 1])
    np.testing.assert_array_equal(thickness[0], [np.float32(1.3) - np.float32(1.0), 0.0, 0.0, 0.0,
                                                 np.float32(1.5) - np.float32(1.0)])


def test_object_stats_count_exits_and_back_faces():
    f = first_exit(DATA)
    assert f.backface_first[0].tolist() == [False, False, False, True, False]
    one, two = object_stats(f, 2)
    assert one == {"pixels": 2, "pixels_without_exit": 0, "pixels_exit_other_object": 1, "backface_first_px": 1}
    assert two == {"pixels": 1, "pixels_without_exit": 1, "pixels_exit_other_object": 0, "backface_first_px": 0}


# -- all-hits encoding -------------------------------------------------------------------------------

M = 4  # hits recorded per pixel (2L + 2 for L = 1)


def hit_pixels(*pixels):
    """(1, n, M, 3) float32 hits from per-pixel lists of (z, back face?, object index)."""
    out = np.zeros((1, len(pixels), M, 3), np.float32)
    for i, hits in enumerate(pixels):
        for k, (z, back, obj) in enumerate(hits):
            out[0, i, k] = (z, float(back), obj)
    return out


HITS = hit_pixels(
    [(1.0, 0, 1), (1.3, 1, 1)],                            # one closed object
    [(1.0, 0, 1), (1.2, 1, 1), (2.0, 0, 2), (2.5, 1, 2)],  # one object behind another: two intervals
    [(1.0, 0, 1), (1.1, 0, 2), (1.3, 1, 1), (1.5, 1, 2)],  # two overlapping objects: one interval, their union
    [(0.8, 1, 1), (1.0, 0, 1), (1.4, 1, 1)],               # a back face first (open mesh), then a closed part
    [(1.0, 0, 1)],                                         # an entry whose exit was never recorded
    [(1.0, 0, 1), (1.1, 0, 2), (1.2, 0, 3), (1.3, 0, 3)],  # nested objects: more surfaces than recorded
    [],                                                    # background
)
COUNTS = np.array([[2, 4, 4, 3, 1, 6, 0]], np.int32)
f32 = np.float32


def test_hits_give_the_first_exit_encoding():
    data = hits_to_data(HITS)
    assert data.shape == (1, 7, 4) and data.dtype == np.float32
    r = Rendered(data=data)
    depth = BY_NAME["depth"].decode(r).arrays["depth"][0]
    thickness = BY_NAME["thickness"].decode(r).arrays["thickness"][0]
    instance = BY_NAME["instance"].decode(r).arrays["instance"][0]
    np.testing.assert_array_equal(depth, f32([1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 0.0]))  # depth = entry z
    np.testing.assert_array_equal(instance, [1, 1, 1, 0, 1, 1, 0])
    # thickness = first exit - entry: the overlapping pair exits object 1 first, the open pixel has no entry.
    np.testing.assert_array_equal(thickness, [f32(1.3) - f32(1.0), f32(1.2) - f32(1.0), f32(1.3) - f32(1.0),
                                              0.0, 0.0, 0.0, 0.0])
    f = first_exit(data)
    assert f.exit_id[0].tolist() == [1, 1, 1, 1, 0, 0, 0]
    assert f.backface_first[0].tolist() == [False, False, False, True, False, False, False]


def test_intervals_of_the_union_and_unclosed_ones_flagged():
    layers, unclosed = intervals(HITS, 2)
    assert layers.shape == (1, 7, 2, 2) and layers.dtype == np.float32
    want = np.zeros((7, 2, 2), np.float32)
    want[0, 0] = (1.0, 1.3)
    want[1] = [(1.0, 1.2), (2.0, 2.5)]
    want[2, 0] = (1.0, 1.5)
    want[3, 0] = (1.0, 1.4)  # the back face outside all matter is skipped
    np.testing.assert_array_equal(layers[0], want)
    assert unclosed[0].tolist() == [False, False, False, False, True, True, False]


def test_layers_decoder_reports_only_intervals_cut_off_by_the_recorded_hits():
    r = Rendered(hits=HITS, hit_counts=COUNTS, n_layers=1)
    out = BY_NAME["layers"].decode(r)
    assert out.arrays["layers"].shape == (1, 7, 1, 2)
    np.testing.assert_array_equal(out.arrays["layers"][0, :, 0], intervals(HITS, 1)[0][0, :, 0])
    # The lone entry met 1 surface (an open mesh, not a truncation); the nested ones met 6 of which 4 were kept.
    assert out.stats == {"layers_truncated_px": 1}
    assert out.warnings == ["1 pixels met more than 4 surfaces before their interval 1 closed; its later "
                            "intervals are 0 there"]
    assert BY_NAME["layers"].decode(Rendered(hits=HITS[:, :4], hit_counts=COUNTS[:, :4])).warnings == []


def test_hits_and_amodal_from_the_render_channels():
    h, w, n_objects = 2, 3, 2
    channels = {f"xs_hit_{k}.{c}": np.full((h, w), 10 * k + i, np.float32) for k in range(M)
                for i, c in enumerate("RGB")}
    channels["xs_hits.X"] = np.full((h, w), 2.0000002, np.float32)
    channels["xs_amodal_1.X"] = np.float32([[0, 1, 2], [0, 0, 0]])
    channels["xs_amodal_2.X"] = np.float32([[0, 0, 0], [0.4, 0.6, 3]])
    hits, counts, amodal = hits_from_channels(channels, M, n_objects, (h, w))
    assert hits.shape == (h, w, M, 3) and hits.dtype == np.float32
    np.testing.assert_array_equal(hits[1, 2], [[0, 1, 2], [10, 11, 12], [20, 21, 22], [30, 31, 32]])
    assert counts.dtype == np.int32 and np.all(counts == 2)
    assert amodal.dtype == np.uint8 and amodal.shape == (n_objects, h, w)
    np.testing.assert_array_equal(amodal, [[[0, 1, 1], [0, 0, 0]], [[0, 0, 0], [0, 1, 1]]])
    assert BY_NAME["amodal"].decode(Rendered(amodal=amodal)).arrays["amodal"] is amodal
    empty = hits_from_channels(channels, M, 0, (h, w))[2]
    assert empty.shape == (0, h, w) and empty.dtype == np.uint8


# -- RGB ---------------------------------------------------------------------------------------------

def test_rgb_decoder_gives_straight_alpha_srgb():
    rgba = np.float32([[[0.25, 0.0, 0.5, 0.5],   # half covered: straight colour is twice the premultiplied one
                        [1.0, 1.0, 1.0, 1.0],
                        [0.0, 0.0, 0.0, 0.0],     # empty
                        [2.0, 0.001, 0.0, 1.0]]])  # over-exposed clips; the linear toe of the sRGB curve
    out = BY_NAME["rgb"].decode(Rendered(rgba=rgba)).arrays
    assert out["rgb"].dtype == np.uint8 and out["rgb"].shape == (1, 4, 3)
    assert out["alpha"].dtype == np.float32 and out["alpha"].shape == (1, 4)
    srgb_half = round((1.055 * 0.5 ** (1 / 2.4) - 0.055) * 255)
    np.testing.assert_array_equal(out["rgb"][0], [[srgb_half, 0, 255], [255, 255, 255], [0, 0, 0],
                                                  [255, round(12.92 * 0.001 * 255), 0]])
    np.testing.assert_array_equal(out["alpha"][0], [0.5, 1.0, 0.0, 1.0])
    np.testing.assert_array_equal(rgba_to_srgb8(rgba)[0], out["rgb"])


# -- EXR files ---------------------------------------------------------------------------------------

def test_exr_readers_return_float32_channels_row_0_at_the_top(tmp_path):
    a = np.arange(6, dtype=np.float32).reshape(2, 3)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {c: a + i for i, c in enumerate("RGBA")}).write(str(tmp_path / "rgba.exr"))
    rgba = read_exr_rgba(tmp_path / "rgba.exr")
    assert rgba.shape == (2, 3, 4) and rgba.dtype == np.float32
    np.testing.assert_array_equal(rgba[0, 2], [2, 3, 4, 5])
    OpenEXR.File(header, {"ViewLayer.xs_hits.X": a, "ViewLayer.Combined.R": 2 * a}).write(str(tmp_path / "ml.exr"))
    layers = read_exr_layers(tmp_path / "ml.exr")
    assert set(layers) == {"xs_hits.X", "Combined.R"}
    np.testing.assert_array_equal(layers["Combined.R"], 2 * a)
