"""The one mesh reader and the one closed-solid test, shared by the renderer and the pipelines (trimesh only).

Thickness (the first exit behind the first entry of a ray) is defined only for a closed surface whose
normals point outwards. :func:`check_solid` tells the three cases apart on the geometry alone: UV and normal
seams (textured OBJ files split vertices along them) are welded first, so a seam is not a hole.

- closed and outward: a solid, ready to render;
- closed but **inside-out** (inverted winding, negative volume): :func:`read_solid` flips its faces and says so;
- **open** (edges used by one face only): thickness is undefined where a ray leaves through the hole;
  :func:`fill_open` tries ``trimesh``'s hole filling and checks the result again.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

#: The mesh files :func:`read_mesh` reads (lower case): scene files may name them, mesh-folder sources list them.
#: A ``.gltf`` file may refer to ``.bin`` buffers and textures beside it; trimesh resolves them from its folder.
MESH_SUFFIXES = (".obj", ".ply", ".stl", ".glb", ".gltf")


class MeshError(ValueError):
    """A mesh file that cannot be used; the message names the file and what is wrong."""


@dataclass(frozen=True)
class SolidCheck:
    """What :func:`check_solid` found, on the welded geometry.

    open_edges : edges used by exactly one face; boundary_loops : connected chains of them (holes);
    nonmanifold_edges : edges used by more than two faces; winding_consistent : neighbouring faces agree;
    inside_out : closed, consistently wound and of negative signed volume (normals point inwards).
    """

    open_edges: int
    boundary_loops: int
    nonmanifold_edges: int
    winding_consistent: bool
    inside_out: bool

    @property
    def closed(self) -> bool:
        """Every edge shared by exactly two faces and the winding consistent (possibly inside-out)."""
        return self.open_edges == 0 and self.nonmanifold_edges == 0 and self.winding_consistent

    @property
    def solid(self) -> bool:
        """Closed with outward normals: thickness is defined on it."""
        return self.closed and not self.inside_out

    def describe(self) -> str:
        """What is wrong, in words (empty for a solid)."""
        if self.solid:
            return ""
        if self.closed:
            return "closed but inside-out (faces wound inwards, negative volume)"
        parts = []
        if self.open_edges:
            parts.append(f"open: {self.open_edges} boundary edges in {self.boundary_loops} hole(s)")
        if self.nonmanifold_edges:
            parts.append(f"{self.nonmanifold_edges} edges shared by more than two faces")
        if not self.winding_consistent and not parts:
            parts.append("inconsistent face winding")
        return "; ".join(parts)


def read_mesh(path: Path) -> trimesh.Trimesh:
    """Load ``path`` as one triangle mesh, coordinates as stored (scenes such as GLB are concatenated).

    Raises :class:`MeshError` naming the file for unreadable files, no triangles or non-finite vertices.
    """
    path = Path(path)
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:  # trimesh raises many types (ValueError, KeyError, IndexError, ...)
        raise MeshError(f"{path}: cannot read mesh ({type(e).__name__}: {e})") from e
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise MeshError(f"{path}: cannot read mesh (no triangles found)")
    if not np.all(np.isfinite(loaded.vertices)):
        raise MeshError(f"{path}: mesh has NaN or infinite vertex coordinates")
    return loaded


def welded(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The mesh's geometry alone (no UVs or normals), with coincident vertices merged."""
    geom = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.faces), process=False)
    geom.merge_vertices(merge_tex=True, merge_norm=True)
    return geom


def check_solid(mesh: trimesh.Trimesh) -> SolidCheck:
    """Open edges, holes, non-manifold edges, winding and orientation of ``mesh``'s geometry."""
    geom = welded(mesh)
    edges = geom.edges_sorted
    _, counts = np.unique(edges, axis=0, return_counts=True) if len(edges) else (None, np.zeros(0, int))
    open_edges = int((counts == 1).sum())
    loops = 0
    if open_edges:
        uniq, cnt = np.unique(edges, axis=0, return_counts=True)
        boundary = uniq[cnt == 1]
        loops = len(trimesh.graph.connected_components(boundary, min_len=1))
    consistent = bool(geom.is_winding_consistent)
    closed = open_edges == 0 and not (counts > 2).any() and consistent
    inside_out = bool(closed and geom.volume < 0)
    return SolidCheck(open_edges, loops, int((counts > 2).sum()), consistent, inside_out)


def is_closed_solid(mesh: trimesh.Trimesh) -> bool:
    """True if ``mesh``'s geometry is closed, consistently wound and outward facing (UV/normal seams ignored)."""
    return check_solid(mesh).solid


def flip_inside_out(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """A copy with every face's winding reversed (UVs and vertex order kept), so normals point outwards."""
    flipped = mesh.copy()
    flipped.faces = np.ascontiguousarray(np.asarray(mesh.faces)[:, ::-1])
    return flipped


def read_solid(path: Path) -> tuple[trimesh.Trimesh, SolidCheck, list[str]]:
    """Read ``path`` and fix what can be fixed without guessing: an inside-out closed mesh is flipped.

    Returns ``(mesh, check of the mesh as read, warnings naming the file)``; an open mesh comes back unchanged
    (its check says so), for the caller's policy.
    """
    mesh = read_mesh(path)
    check = check_solid(mesh)
    warnings = []
    if check.inside_out:
        mesh = flip_inside_out(mesh)
        warnings.append(f"{path}: mesh is closed but inside-out (normals point inwards); its faces were flipped")
    return mesh, check, warnings


def fill_open(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, SolidCheck]:
    """Close the holes of an open mesh with ``trimesh.repair.fill_holes`` (on the welded geometry; UVs are
    lost) and fix an inside-out result; returns the repaired mesh and its check (``solid`` says if it worked)."""
    geom = welded(mesh)
    trimesh.repair.fill_holes(geom)
    trimesh.repair.fix_winding(geom)
    check = check_solid(geom)
    if check.inside_out:
        geom = flip_inside_out(geom)
        check = check_solid(geom)
    return geom, check
