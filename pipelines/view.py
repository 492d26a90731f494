"""Look at samples: one PNG per sample with every image field of a shard, colour bars in physical units.

``xsection view SHARD_OR_DIR [--index I ...] [--keys rgb depth ...] [--save DIR]`` writes
``DIR/<shard>_<row>.png`` per sample: RGB, depth and thickness (colour-mapped, with a colour bar in mm),
the silhouette, where present the amodal silhouette (the occluded part in orange) and the solid intervals of
``layers`` (one tile per layer: the interval's length, mm), and any other per-pixel dataset the shard holds
(colour bar in its ``units`` attribute).
Samples are numbered in dataset order: a shard's rows, or for a dataset folder the manifest's shards in turn.

A BOP scene folder (``DIR/<split>/<scene>``, as ``xsection scenes`` writes it) or a BOP dataset folder (its
manifest says ``format: bop``) is viewed frame by frame (:func:`write_bop_views`): ``--index`` numbers its
images in order (the scenes in turn), and each PNG ``<scene>_<im_id>.png`` shows RGB, depth (colour bar in mm),
the masks (each visible mask filled with its instance's colour, :data:`INSTANCE_COLORS`, and the outline of each
amodal mask in a lighter tint of it), thickness (mm) and, where the scene has them, the layers.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from xsection_toolkit.dataset_spec import bop, preview
from xsection_toolkit.dataset_spec import shards as spec

#: Unit labels of colour bars: (label, factor from the stored unit) by the stored unit.
_DISPLAY_UNITS = {"m": ("mm", 1000.0)}
ZOOM = 3


def sample_list(source: Path) -> list[tuple[Path, int]]:
    """(shard path, row) of every sample of a shard file or a dataset folder, in dataset order."""
    import h5py

    source = Path(source)
    if source.is_dir():
        return spec.sample_locations(source)
    if not source.exists():
        raise FileNotFoundError(f"{source}: no such shard or dataset folder")
    try:
        with h5py.File(source, "r") as h5:
            n = int(h5.attrs.get("num_samples", len(h5["split"]) if "split" in h5 else 0))
    except OSError as exc:
        raise spec.SpecError(f"{source}: not a readable HDF5 shard ({exc})") from exc
    return [(source, r) for r in range(n)]


def image_keys(h5) -> list[str]:
    """The per-pixel datasets of an open shard: the spec's image fields first, then any other (N, H, W[, C])."""
    h, w = int(h5.attrs["crop_height"]), int(h5.attrs["crop_width"])
    spec_keys = [f.name for f in spec.ALL_FIELDS if f.image and f.name in h5]
    extra = sorted(k for k in h5 if k not in spec_keys and isinstance(h5[k].shape, tuple)
                   and len(h5[k].shape) in (3, 4) and h5[k].shape[1:3] == (h, w))
    return spec_keys + extra


def _unit_of(h5, key: str) -> str:
    unit = h5[key].attrs.get("units")
    if unit is None and key in spec.FIELD_BY_NAME:
        unit = spec.FIELD_BY_NAME[key].unit
    return unit.decode() if isinstance(unit, bytes) else str(unit or "")


def _tile(h5, key: str, row: int) -> np.ndarray:
    """One field of one sample as an RGB tile, zoomed, titled, with a colour bar where values are physical."""
    import cv2

    value = np.asarray(h5[key][row])
    unit = _unit_of(h5, key)
    title, bar = key, None
    if key == "layers":
        return _layer_tiles(value)
    if key == "amodal_mask" and "mask" in h5:
        mask = np.asarray(h5["mask"][row])
        img = preview.amodal_image(mask, value)
        occluded = (f", occluded {100 * float(h5['occluded_fraction'][row]):.0f}%" if "occluded_fraction" in h5 else "")
        title = f"{key} ({int((value > 0).sum())} px{occluded})"
    elif value.ndim == 3 and value.shape[2] == 3 and value.dtype == np.uint8:
        img = value
    elif key == "mask" or (value.dtype == np.uint8 and value.max() <= 1):
        img = preview.mask_image(value)
        title = f"{key} ({int((value > 0).sum())} px)"
    else:
        v = value.astype(np.float32) if value.ndim == 2 else value[..., 0].astype(np.float32)
        lo, hi = preview.value_range(v)
        if key == "thickness":
            lo = 0.0  # thickness starts at 0 on the silhouette's rim; the bar shows the absolute scale
        label, factor = _DISPLAY_UNITS.get(unit, (unit or "value", 1.0))
        img = preview.colorize(v, lo, hi)
        title, bar = f"{key} [{label}] {lo * factor:.0f}-{hi * factor:.0f}", (lo, hi, label, factor)
    img = cv2.resize(img, None, fx=ZOOM, fy=ZOOM, interpolation=cv2.INTER_NEAREST)
    img = preview.label(img, title)
    if bar is not None:
        img = preview.with_colorbar(img, *bar)
    return img


def _layer_tiles(layers: np.ndarray, zoom: int = ZOOM) -> np.ndarray:
    """Tiles of one sample's ``layers`` (L, 2, H, W) float32 m: the length of each interval (z_exit - z_entry) on
    one colour scale, titled with the layer and its pixel count; enlarged ``zoom`` times."""
    import cv2

    lengths = np.where(layers[:, 1] > 0, layers[:, 1] - layers[:, 0], 0.0).astype(np.float32)
    hi = max(float(lengths.max()), 1e-3)
    tiles = []
    for k, length in enumerate(lengths):
        img = cv2.resize(preview.colorize(length, 0.0, hi), None, fx=zoom, fy=zoom, interpolation=cv2.INTER_NEAREST)
        tiles.append(preview.label(img, f"layer {k} [mm] 0-{1000 * hi:.0f} ({int((layers[k, 1] > 0).sum())} px)"))
    return preview.with_colorbar(preview.hstack(tiles), 0.0, hi)


def sample_image(h5, row: int, keys: list[str] | None = None) -> np.ndarray:
    """(H', W', 3) uint8: the sample's tiles side by side under a header (shard, row, object, split, index)."""
    import cv2

    keys = keys or image_keys(h5)
    unknown = [k for k in keys if k not in h5]
    if unknown:
        raise spec.SpecError(f"{h5.filename}: no field {unknown[0]!r} (fields: {', '.join(sorted(h5))})")
    body = preview.hstack([_tile(h5, k, row) for k in keys])
    names = h5.attrs.get("object_names")
    obj = int(h5["object_id"][row]) if "object_id" in h5 else -1
    try:
        import json

        name = json.loads(names)[obj] if names is not None and obj >= 0 else str(obj)
    except (ValueError, IndexError, TypeError):
        name = str(obj)
    split = spec.SPLITS[int(h5["split"][row])] if "split" in h5 else "?"
    index = int(h5["sample_index"][row]) if "sample_index" in h5 else row
    header = np.full((18, body.shape[1], 3), 255, np.uint8)
    cv2.putText(header, f"{Path(h5.filename).name} row {row}: sample {index}, {name}, {split}", (4, 13),
                cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([header, body], axis=0)


# -- BOP frames ---------------------------------------------------------------------------------------------------
#: Instance colours of the mask tile, RGB, by gt index (cycled): distinct hues, none black or white.
INSTANCE_COLORS = np.array([(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48),
                            (145, 30, 180), (70, 240, 240), (240, 50, 230), (210, 245, 60), (0, 128, 128),
                            (170, 110, 40), (128, 0, 0)], np.uint8)
#: What a BOP frame view can show (``--keys``), and what it shows by default (with ``layers`` where present).
BOP_KEYS = ("rgb", "depth", "masks", "thickness", "back_depth", "layers")
BOP_DEFAULT_KEYS = ("rgb", "depth", "masks", "thickness", "layers")


def instance_color(k: int) -> np.ndarray:
    """(3,) uint8 RGB fill of the mask of gt index ``k``."""
    return INSTANCE_COLORS[k % len(INSTANCE_COLORS)]


def amodal_outline(amodal: np.ndarray) -> np.ndarray:
    """(H, W) bool: the pixels of an (H, W) bool mask with a 4-neighbour outside it (or at the frame's edge)."""
    import cv2

    inner = cv2.erode(amodal.astype(np.uint8), np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8),
                      borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return amodal & (inner == 0)


def mask_tile(visible: np.ndarray, amodal: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 of (N, H, W) bool visible and amodal masks: black, each visible mask in
    :func:`instance_color`, then each amodal mask's outline (:func:`amodal_outline`) halfway to white."""
    n, h, w = visible.shape
    out = np.zeros((h, w, 3), np.uint8)
    for k in range(n):
        out[visible[k]] = instance_color(k)
    for k in range(n):
        out[amodal_outline(amodal[k])] = (instance_color(k).astype(np.uint16) + 255) // 2
    return out


def is_bop(source: Path) -> bool:
    """A BOP scene folder (``scene_camera.json``) or a BOP dataset folder (manifest ``format: bop``)."""
    import json

    source = Path(source)
    if (source / bop.SCENE_CAMERA).is_file():
        return True
    try:
        return json.loads((source / spec.MANIFEST).read_text()).get("format") == "bop"
    except (OSError, ValueError, AttributeError):
        return False


def bop_frames(source: Path) -> list:
    """The images (:class:`~xsection_toolkit.dataset_spec.bop.BopImage`) of a BOP scene folder, or of every
    scene a BOP dataset folder's manifest lists, in order."""
    source = Path(source)
    if (source / bop.SCENE_CAMERA).is_file():
        return bop.read_scene(source)
    manifest = spec.read_manifest(source)
    split = manifest.get("split")
    if not isinstance(split, str) or not spec.is_plain_file_name(split):
        raise spec.SpecError(f"{source / spec.MANIFEST}: field 'split': {split!r} is not a folder name")
    return [im for scene_id in manifest.get("scenes_written", [])
            for im in bop.read_scene(bop.scene_dir(source, split, int(scene_id)))]


def _value_tile(values_mm: np.ndarray, title: str, from_zero: bool = False) -> np.ndarray:
    lo, hi = preview.value_range(values_mm)
    lo = 0.0 if from_zero else lo
    tile = preview.label(preview.colorize(values_mm, lo, hi), f"{title} [mm] {lo:.0f}-{hi:.0f}")
    return preview.with_colorbar(tile, lo, hi, "mm", 1.0)


def bop_frame_image(im, keys: list[str] | None = None) -> np.ndarray:
    """(H', W', 3) uint8: one BOP image's tiles side by side under a header (scene, image, objects).

    im : a :class:`~xsection_toolkit.dataset_spec.bop.BopImage`; keys : of :data:`BOP_KEYS` (default
    :data:`BOP_DEFAULT_KEYS`, ``layers`` only where the scene has them)."""
    import cv2

    keys = list(keys or [k for k in BOP_DEFAULT_KEYS if k != "layers" or im.num_layers])
    unknown = [k for k in keys if k not in BOP_KEYS]
    if unknown:
        raise ValueError(f"--keys {unknown[0]}: a BOP frame shows {', '.join(BOP_KEYS)}")
    tiles = []
    for key in keys:
        if key == "rgb":
            tiles.append(preview.label(im.rgb(), "rgb"))
        elif key == "depth":
            tiles.append(_value_tile(im.depth_mm(), "depth"))
        elif key == "masks":
            visible, amodal = im.masks(True), im.masks(False)
            tiles.append(preview.label(mask_tile(visible, amodal), f"mask_visib, mask outlines ({len(visible)})"))
        elif key in ("thickness", "back_depth"):
            tiles.append(_value_tile(im.extra_mm(key), key, from_zero=key == "thickness"))
        else:
            layers = im.layers_mm()
            if layers is None:
                raise bop.BopError(f"{im.folder / bop.SCENE_CAMERA}: image {im.im_id}: no layers (render.layers 1)")
            tiles.append(_layer_tiles(layers / 1000.0, zoom=1))
    body = preview.hstack(tiles)
    header = np.full((18, body.shape[1], 3), 255, np.uint8)
    ids = ", ".join(str(int(i)) for i in im.obj_ids)
    cv2.putText(header, f"{im.folder.name} image {im.im_id}: {len(im.obj_ids)} objects (obj_id {ids})", (4, 13),
                cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([header, body], axis=0)


def _chosen(indices: list[int] | None, count: int, n: int, has: str) -> list[int]:
    """The ``--index`` list (default: the first ``count`` of ``n``), each refused unless in 0..n-1."""
    chosen = list(range(min(count, n))) if indices is None else list(indices)
    bad = [i for i in chosen if not 0 <= i < n]
    if bad:
        raise ValueError(f"--index {bad[0]}: {has} 0..{n - 1}")
    return chosen


def write_bop_views(source: Path, indices: list[int] | None = None, keys: list[str] | None = None,
                    save: Path | None = None, count: int = 8) -> list[Path]:
    """One PNG per chosen image of a BOP scene or dataset folder (``indices`` in frame order; default: the first
    ``count``), ``<scene>_<im_id:06d>.png`` in ``save`` (default ``<dataset>/previews/view``)."""
    source = Path(source)
    frames = bop_frames(source)
    if not frames:
        raise spec.SpecError(f"{source}: no images")
    chosen = _chosen(indices, count, len(frames), f"{source} has images")
    root = source.parent.parent if (source / bop.SCENE_CAMERA).is_file() else source
    save = Path(save) if save else root / "previews" / "view"
    written = []
    for i in chosen:
        im = frames[i]
        target = save / f"{im.folder.name}_{im.im_id:06d}.png"
        preview.write_png(target, bop_frame_image(im, keys))
        written.append(target)
    return written


def write_views(source: Path, indices: list[int] | None = None, keys: list[str] | None = None,
                save: Path | None = None, count: int = 8) -> list[Path]:
    """Write one PNG per chosen sample (``indices`` in dataset order; default: the first ``count``) to
    ``save`` (default: ``<dataset>/previews/view``); returns the written paths. A BOP folder is viewed by
    :func:`write_bop_views`."""
    import h5py

    source = Path(source)
    if source.is_dir() and is_bop(source):
        return write_bop_views(source, indices, keys, save, count)
    samples = sample_list(source)
    if not samples:
        raise spec.SpecError(f"{source}: no samples")
    chosen = _chosen(indices, count, len(samples), f"{source} has samples")
    root = source if source.is_dir() else source.parent.parent
    save = Path(save) if save else root / "previews" / "view"
    written = []
    handles: dict = {}
    try:
        for i in chosen:
            path, row = samples[i]
            h5 = handles.setdefault(path, h5py.File(path, "r"))
            target = save / f"{path.stem}_{row:04d}.png"
            preview.write_png(target, sample_image(h5, row, keys))
            written.append(target)
    finally:
        for h in handles.values():
            h.close()
    return written


def cli_add_arguments(p) -> None:
    """The ``xsection view`` options."""
    p.add_argument("source", metavar="SHARD_OR_DIR", help="a shard (.h5), a dataset folder (with manifest.json), or "
                                                          "a BOP scene folder (DIR/<split>/<scene>) or BOP dataset")
    p.add_argument("--index", type=int, nargs="+", help="sample numbers in dataset order, or image numbers of a BOP "
                                                        "scene / dataset in order (default: the first --count)")
    p.add_argument("--count", type=int, default=8, help="samples to show when no --index is given (default 8)")
    p.add_argument("--keys", nargs="+", help="fields to show (default: every per-pixel field: rgb depth mask thickness ...)")
    p.add_argument("--save", metavar="DIR", help="output folder (default: DATASET/previews/view)")


def cli_run(args) -> int:
    """``xsection view``: write the PNGs and name them."""
    for path in write_views(Path(args.source), args.index, args.keys, Path(args.save) if args.save else None,
                            args.count):
        print(f"wrote {path}")
    return 0
