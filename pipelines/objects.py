"""Object model sources: the embedded procedural set, the YCB object-set layout, any folder of meshes.

Every source returns a list of :class:`ObjectModel`, sorted by name. Mesh coordinates are meant as stored
(metres, the file's own axes; z up for the embedded set): a reader that converts axes must be told not to
(Blender's OBJ importer by default turns Y-up into Z-up, i.e. rotates every model 90 degrees about x;
``bpy.ops.wm.obj_import(..., forward_axis='Y', up_axis='Z')`` keeps them). trimesh reads them as stored.

Thickness is only defined for closed surfaces, so every model is checked once when its source is loaded
(``xsection_toolkit.dataset_spec.meshes``, the same test the renderer uses): ``watertight`` means every edge
shared by exactly two faces and consistently wound, after merging vertices that only differ in UV or normal
(textured OBJ files split vertices along UV seams; that is not a hole). A closed mesh is also probed for parts
inside other parts (overlapping shells such as two boxes concatenated into one file, or a surface passing
through itself: ``meshes.find_overlaps``), where a ray's first exit lies inside the solid. :func:`check_models`
applies a thickness dataset's policy (``objects.repair``): inside-out closed meshes are flipped (by the renderer)
with a warning, open ones are an error, filled, or skipped; overlapping shells are replaced by their union
whatever the policy (the solid they enclose is not a guess), and a mesh whose union still overlaps (a shell
that intersects itself) is an error, or skipped with ``skip``.
"""

from __future__ import annotations

import hashlib
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np
import trimesh

from xsection_toolkit.dataset_spec.files import write_bytes_atomic
from xsection_toolkit.dataset_spec.meshes import (  # noqa: F401
    MESH_SUFFIXES,
    MeshError,
    check_solid,
    fill_open,
    find_overlaps,
    is_closed_solid,
    read_mesh,
    union_shells,
)
from xsection_toolkit.pipelines import procedural

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
EMBEDDED_VERSION = "objects-v1"
# ``002_master_chef_can``, and the lettered variants of the full set such as ``072-a_toy_airplane``.
YCB_DIR_RE = re.compile(r"^\d{3}(-[a-z])?_\w+$")
YCB_LAYOUTS = (("google_16k", "textured.obj", "texture_map.png"), ("tsdf", "textured.obj", "textured.png"))


class ObjectSourceError(ValueError):
    """An object source cannot be used; the message names the file, folder or spec field."""


@dataclass(frozen=True)
class ObjectModel:
    """One object model on disk.

    Attributes
    ----------
    name : str
        Unique within its source (YCB: the folder name, e.g. ``002_master_chef_can``).
    mesh_path : Path
        OBJ, PLY, STL, GLB or glTF (:data:`MESH_SUFFIXES`), metres.
    texture_path : Path or None
        Diffuse texture image, if one was found (an OBJ's MTL ``map_Kd``, or the YCB texture file).
    watertight : bool
        Closed and consistently wound (see the module docstring); thickness is undefined otherwise.
    extent_m : (3,) tuple of float or None
        Axis-aligned bounding-box size in metres.
    source : str
        ``"embedded"``, ``"ycb"`` or ``"folder"``.
    inside_out : bool
        Closed but wound inwards (negative volume); the renderer flips its faces.
    problem : str
        What is wrong with the mesh in words (open edges and holes, ...); empty for a solid.
    overlap : str
        For a closed mesh, which of its shells overlap or intersect themselves (``meshes.find_overlaps``);
        empty when none do.
    """

    name: str
    mesh_path: Path
    texture_path: Path | None
    watertight: bool
    extent_m: tuple[float, float, float] | None = None
    source: str = "folder"
    inside_out: bool = False
    problem: str = ""
    overlap: str = ""


# ------------------------------------------------------------------------------------------ reading


def _extent(mesh: trimesh.Trimesh) -> tuple[float, float, float]:
    e = np.ptp(np.asarray(mesh.vertices), axis=0)
    return (float(e[0]), float(e[1]), float(e[2]))


def _mtl_texture(obj_path: Path) -> Path | None:
    """The first ``map_Kd`` image of the MTL files an OBJ names, if it exists."""
    try:
        head = obj_path.read_text(errors="replace")
    except OSError:
        return None
    for m in re.finditer(r"^\s*mtllib\s+(.+?)\s*$", head, re.MULTILINE):
        mtl = obj_path.parent / m.group(1)
        if not mtl.is_file():
            continue
        # map_Kd may carry options (``-s 1 1 1``) before the file name.
        text = mtl.read_text(errors="replace")
        for k in re.finditer(r"^\s*map_Kd\s+(?:-\S+\s+\S+\s+)*(.+?)\s*$", text, re.MULTILINE):
            tex = mtl.parent / k.group(1)
            if tex.is_file():
                return tex
    return None


def _model(name: str, mesh_path: Path, texture_path: Path | None, source: str) -> ObjectModel:
    try:
        mesh = read_mesh(mesh_path)
    except MeshError as e:
        raise ObjectSourceError(str(e)) from e
    check = check_solid(mesh)
    overlap = find_overlaps(mesh) if check.closed else None
    return ObjectModel(name, mesh_path, texture_path, check.closed, _extent(mesh), source, check.inside_out,
                       check.describe(), overlap.describe() if overlap else "")


REPAIR_CHOICES = ("error", "fill", "skip")
#: ``objects.repair`` when the config does not say: an open mesh stops a thickness dataset.
REPAIR_DEFAULT = "error"


def repaired_cache_dir() -> Path:
    """Where :func:`check_models` writes filled meshes: ``$XDG_CACHE_HOME/xsection/repaired``."""
    return default_cache_dir().parent / "repaired"


def check_models(models: list[ObjectModel], repair: str = REPAIR_DEFAULT, cache_dir: Path | None = None
                 ) -> tuple[list[ObjectModel], list[str]]:
    """Apply a thickness dataset's mesh policy; returns ``(models to use, warnings naming each file)``.

    Inside-out closed meshes are kept (the renderer flips their faces) with a warning. Open meshes:
    ``repair="error"`` raises :class:`ObjectSourceError` naming the file and its holes; ``"skip"`` drops them
    with a warning; ``"fill"`` closes the holes (``trimesh.repair.fill_holes``), checks again, and uses the
    filled copy (PLY under ``cache_dir``, default :func:`repaired_cache_dir`; UVs and texture are lost), or
    raises if it is still open. Closed meshes with overlapping shells (``ObjectModel.overlap``) are replaced by
    their union (a PLY there too, without texture) under every policy; one whose union still overlaps is an
    error (``skip``: dropped).
    """
    if repair not in REPAIR_CHOICES:
        raise ObjectSourceError(f"objects.repair: expected one of {list(REPAIR_CHOICES)}, got {repair!r}")
    kept, notes = [], []
    for m in models:
        if m.inside_out:
            notes.append(f"{m.mesh_path}: mesh is closed but inside-out (normals point inwards); "
                         f"its faces are flipped when rendered")
        if m.watertight and m.overlap:
            united, left = union_shells(read_mesh(m.mesh_path))
            if left is not None or not check_solid(united).solid:
                why = left.describe() if left is not None else check_solid(united).describe()
                if repair == "skip":
                    notes.append(f"{m.mesh_path}: object {m.name!r} skipped (objects.repair: skip): {m.overlap}; "
                                 f"their union is still not a solid ({why})")
                    continue
                raise ObjectSourceError(f"{m.mesh_path}: field 'objects': mesh of object {m.name!r} is not a solid: "
                                        f"{m.overlap}; their boolean union is still not one ({why}). Fix the mesh, "
                                        f"or set objects.repair to 'skip'")
            out = _cached_repair(m.mesh_path, united, "union", cache_dir)
            notes.append(f"{m.mesh_path}: object {m.name!r}: {m.overlap}; replaced by their boolean union, "
                         f"rendered from {out} without its texture")
            kept.append(ObjectModel(m.name, out, None, True, _extent(united), m.source))
            continue
        if m.watertight:
            kept.append(m)
            continue
        if repair == "error":
            raise ObjectSourceError(f"{m.mesh_path}: field 'objects': mesh of object {m.name!r} is not a closed "
                                    f"solid ({m.problem}); thickness is undefined on it. Fix the mesh, or set "
                                    f"objects.repair to 'fill' or 'skip'")
        if repair == "skip":
            notes.append(f"{m.mesh_path}: object {m.name!r} skipped (objects.repair: skip): {m.problem}")
            continue
        filled, check = fill_open(read_mesh(m.mesh_path))
        overlap = find_overlaps(filled) if check.solid else None
        if overlap is not None:  # the patches closed the holes, but shells of the mesh overlap
            filled, left = union_shells(filled)
            if left is not None:
                raise ObjectSourceError(f"{m.mesh_path}: field 'objects.repair': object {m.name!r} filled is not a "
                                        f"solid: {left.describe()}; fix the mesh or skip it")
            check = check_solid(filled)
        if not check.solid:
            raise ObjectSourceError(f"{m.mesh_path}: field 'objects.repair': filling the holes of object {m.name!r} "
                                    f"left it {check.describe()} (was {m.problem}); fix the mesh or skip it")
        out = _cached_repair(m.mesh_path, filled, "filled", cache_dir)
        notes.append(f"{m.mesh_path}: object {m.name!r} was {m.problem}; holes filled (objects.repair: fill), "
                     f"rendered from {out} without its texture")
        kept.append(ObjectModel(m.name, out, None, True, _extent(filled), m.source))
    if not kept:
        raise ObjectSourceError(f"field 'objects': no usable object left after objects.repair: {repair}")
    return kept, notes


def _cached_repair(source: Path, mesh: trimesh.Trimesh, kind: str, cache_dir: Path | None) -> Path:
    """Write a repaired copy of ``source`` once, named by the source's content, under ``cache_dir``."""
    folder = Path(cache_dir) if cache_dir is not None else repaired_cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    key = hashlib.sha256(Path(source).read_bytes()).hexdigest()[:16]
    out = folder / f"{Path(source).stem}-{key}-{kind}.ply"
    if not out.is_file():
        _atomic_write(out, mesh.export(file_type="ply"))
    return out


def _filter(models: list[ObjectModel], names: Iterable[str] | None, where: str) -> list[ObjectModel]:
    if names is None:
        return models
    names = list(names)
    by_name = {m.name: m for m in models}
    missing = [n for n in names if n not in by_name]
    if missing:
        raise ObjectSourceError(f"{where}: no object named {missing} (available: {sorted(by_name)})")
    return [by_name[n] for n in sorted(set(names))]


def require_folder(root: Path, what: str) -> Path:
    """``root`` (``~`` expanded) if it is a folder, else :class:`ObjectSourceError` naming it as ``what``'s."""
    root = Path(root).expanduser()
    if not root.exists():
        raise ObjectSourceError(f"{root}: {what} folder does not exist")
    if not root.is_dir():
        raise ObjectSourceError(f"{root}: {what} root is not a folder")
    return root


# ----------------------------------------------------------------------------------------- embedded


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/xsection/objects-v1`` (``~/.cache/...`` when unset)."""
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "xsection" / EMBEDDED_VERSION


def _atomic_write(path: Path, data: bytes) -> None:
    """Write a cache file atomically; jobs filling the same cache at once each write their own temporary file."""
    # 0644 whatever the umask: a shared cache must be readable by other users' jobs.
    write_bytes_atomic(path, data, per_thread=True, mode=0o644)


def _png_bytes(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ObjectSourceError("PNG encoding failed")
    return buf.tobytes()


def write_embedded_object(mesh: procedural.ProceduralMesh, folder: Path) -> tuple[Path, Path]:
    """Write ``<name>.png``, ``<name>.mtl`` and last ``<name>.obj`` into ``folder``; returns (obj, png).

    The OBJ goes last, so an OBJ on disk means its texture and material are complete.
    """
    obj, mtl, png = (folder / f"{mesh.name}{s}" for s in (".obj", ".mtl", ".png"))
    _atomic_write(png, _png_bytes(mesh.texture))
    _atomic_write(mtl, procedural.mtl_text(mesh.name, png.name).encode())
    _atomic_write(obj, procedural.obj_text(mesh, mesh.name).encode())
    return obj, png


def embedded_names() -> list[str]:
    """Names of the embedded procedural objects, in their fixed order."""
    return list(procedural.BUILDERS)


def embedded_objects(cache_dir: Path | None = None, names: Iterable[str] | None = None) -> list[ObjectModel]:
    """The embedded YCB-like set (11 procedural watertight objects), generated on first use.

    Files are ``<cache_dir>/<name>.obj`` + ``.mtl`` + ``.png`` (default :func:`default_cache_dir`);
    objects already complete there are not regenerated. Meshes are in metres, z up, origin at the
    bounding-box centre, each a few thousand faces at most.
    """
    folder = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    wanted = list(procedural.BUILDERS) if names is None else list(names)
    unknown = [n for n in wanted if n not in procedural.BUILDERS]
    if unknown:
        raise ObjectSourceError(f"objects.names: no embedded object named {unknown} (available: {embedded_names()})")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ObjectSourceError(f"{folder}: cannot create the embedded object cache ({e})") from e
    models = []
    for name in sorted(set(wanted)):
        obj, png = folder / f"{name}.obj", folder / f"{name}.png"
        # Building in memory is a few ms and gives the checked extent; only the files are cached.
        mesh = procedural.BUILDERS[name]()
        if not (obj.is_file() and png.is_file() and (folder / f"{name}.mtl").is_file()):
            write_embedded_object(mesh, folder)
        models.append(ObjectModel(name, obj, png, True, mesh.extent_m, "embedded"))
    return models


# ------------------------------------------------------------------------------------------- YCB


def ycb_objects(root: Path, names: Iterable[str] | None = None) -> list[ObjectModel]:
    """Objects in the YCB object-set layout under ``root``.

    Per object folder ``<id>_<name>`` (e.g. ``002_master_chef_can``): ``google_16k/textured.obj`` with
    ``google_16k/texture_map.png``, else ``tsdf/textured.obj`` with ``tsdf/textured.png``. Object folders
    with neither are skipped with a warning; a root with no usable object is an error. Every mesh is read
    (to check it loads and to report watertightness), so this takes a moment on the full set.
    """
    root = require_folder(root, "YCB")
    wanted = None if names is None else set(names)
    models, skipped = [], []
    for d in sorted(p for p in root.iterdir() if p.is_dir() and YCB_DIR_RE.match(p.name)):
        if wanted is not None and d.name not in wanted:
            continue
        for sub, mesh_name, tex_name in YCB_LAYOUTS:
            mesh_path = d / sub / mesh_name
            if mesh_path.is_file():
                tex = d / sub / tex_name
                models.append(_model(d.name, mesh_path, tex if tex.is_file() else _mtl_texture(mesh_path), "ycb"))
                break
        else:
            skipped.append(d.name)
    if skipped:
        warnings.warn(f"{root}: no google_16k/ or tsdf/ textured.obj in {skipped}; skipped", stacklevel=2)
    if not models and wanted is None:
        raise ObjectSourceError(
            f"{root}: no YCB object found "
            "(expected <id>_<name>/google_16k/textured.obj or <id>_<name>/tsdf/textured.obj)"
        )
    return _filter(models, names, str(root))


# ----------------------------------------------------------------------------------------- folder


def mesh_folder_objects(root: Path, names: Iterable[str] | None = None) -> list[ObjectModel]:
    """Every mesh file (:data:`MESH_SUFFIXES`: OBJ, PLY, STL, GLB, glTF) under ``root`` (recursively), one object each.

    The name is the path relative to ``root`` without its suffix (``mug`` for ``root/mug.obj``,
    ``kitchen/mug`` for ``root/kitchen/mug.ply``). The texture is the OBJ's MTL ``map_Kd``, else an image
    with the mesh's stem next to it (``mug.png``/``.jpg``), else none. Hidden files and folders are ignored.
    """
    root = require_folder(root, "mesh")
    paths = sorted(
        p for p in root.rglob("*")
        if p.is_file() and p.suffix.lower() in MESH_SUFFIXES
        and not any(part.startswith(".") for part in p.relative_to(root).parts)
    )
    if not paths:
        raise ObjectSourceError(f"{root}: no mesh file found (looked for {', '.join(MESH_SUFFIXES)})")
    models, seen = [], {}
    for p in paths:
        name = p.relative_to(root).with_suffix("").as_posix()
        if name in seen:
            raise ObjectSourceError(f"{p}: same object name {name!r} as {seen[name]} (rename one of them)")
        seen[name] = p
        tex = _mtl_texture(p) if p.suffix.lower() == ".obj" else None
        if tex is None:
            tex = next((p.with_suffix(s) for s in IMAGE_SUFFIXES if p.with_suffix(s).is_file()), None)
        models.append(_model(name, p, tex, "folder"))
    return _filter(models, names, str(root))


# --------------------------------------------------------------------------------------- layouts


def looks_like_ycb(root: Path) -> bool:
    """True if some folder in ``root`` is a YCB object folder with a mesh (:data:`YCB_LAYOUTS`)."""
    return any(
        d.is_dir() and YCB_DIR_RE.match(d.name) and any((d / sub / m).is_file() for sub, m, _ in YCB_LAYOUTS)
        for d in root.iterdir()
    )
