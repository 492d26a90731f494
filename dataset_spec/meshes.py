"""The one mesh reader and the one closed-solid test, shared by the renderer and the pipelines (trimesh only).

Thickness (the first exit behind the first entry of a ray) is defined only for a closed surface whose
normals point outwards. :func:`check_solid` tells the three cases apart on the geometry alone: UV and normal
seams (textured OBJ files split vertices along them) are welded first, so a seam is not a hole.

- closed and outward: a solid, ready to render;
- closed but **inside-out** (inverted winding, negative volume): :func:`read_solid` flips its faces and says so;
- **open** (edges used by one face only): thickness is undefined where a ray leaves through the hole;
  :func:`fill_open` tries ``trimesh``'s hole filling and checks the result again.

Closed is not enough: two overlapping boxes concatenated into one file are closed and outward, yet a ray through
both meets two entries before the first exit, so the first exit behind the entry is inside the union and the
thickness too thin. :func:`find_overlaps` tells a solid from such a mesh by its winding number (1 just inside
every face, 0 just outside: the generalized winding number of Jacobson et al., "Robust Inside-Outside
Segmentation using Generalized Winding Numbers", SIGGRAPH 2013, as ``manifold3d`` computes it), and
:func:`union_shells` replaces overlapping shells by their boolean union (``manifold3d`` through ``trimesh``).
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


@dataclass(frozen=True)
class Overlap:
    """What :func:`find_overlaps` found: parts of a closed mesh that lie inside other parts of it.

    faces : faces with winding number other than 1 just inside or 0 just outside; total_faces : all faces;
    shells : connected shells of the welded mesh; pairs : ``(shell inside, shell around it)`` for each overlap
    (the same index twice for a shell that intersects itself).
    """

    faces: int
    total_faces: int
    shells: int
    pairs: tuple[tuple[int, int], ...]

    def describe(self) -> str:
        """The overlapping shells, in words."""
        cross = sorted({tuple(sorted(p)) for p in self.pairs if p[0] != p[1]})
        own = sorted({p[0] for p in self.pairs if p[0] == p[1]})
        parts = [f"shells {a} and {b} overlap" for a, b in cross] + [f"shell {a} intersects itself" for a in own]
        return (f"{'; '.join(parts) or 'surfaces intersect'} ({self.shells} closed shell(s); {self.faces} of "
                f"{self.total_faces} faces lie inside the solid), so a ray's first exit is not the solid's")


def _manifold(mesh: trimesh.Trimesh, centre: np.ndarray):
    """``mesh`` moved by ``-centre`` as a double-precision ``manifold3d.Manifold`` (winding numbers are
    unchanged by the shift; near the origin the probes' offsets stay far above the coordinates' rounding)."""
    import manifold3d

    return manifold3d.Manifold(manifold3d.Mesh64(vert_properties=np.asarray(mesh.vertices, np.float64) - centre,
                                                 tri_verts=np.asarray(mesh.faces, np.uint64)))


def find_overlaps(mesh: trimesh.Trimesh) -> Overlap | None:
    """Overlapping shells and self-intersections of a closed mesh, or None for a solid (or a mesh that is not
    closed: :func:`check_solid` reports that). An inside-out mesh is tested as if flipped.

    Every face is probed just inside and just outside its centre (1e-6 of the bounding-box diagonal away):
    on a solid the winding number is 1 and 0 there; a face inside another shell, or inside its own shell where
    the surface passes through itself, gets 2 (or -1). Requires ``manifold3d``.
    """
    geom = welded(mesh)
    check = check_solid(geom)
    if not check.closed:
        return None
    if check.inside_out:
        geom = flip_inside_out(geom)
    middle = geom.bounds.mean(axis=0)
    try:
        whole = _manifold(geom, middle)
    except Exception:  # manifold3d refuses what it cannot take as an oriented 2-manifold
        return None
    eps = 1e-6 * float(np.linalg.norm(geom.extents))
    centre, normal = geom.triangles_center - middle, geom.face_normals
    inner, outer = centre - eps * normal, centre + eps * normal
    w_in = np.asarray(whole.winding_number(inner))
    w_out = np.asarray(whole.winding_number(outer))
    # A degenerate (zero-area) face has no side to probe: it bounds nothing.
    sided = geom.area_faces > (1e-9 * float(np.linalg.norm(geom.extents))) ** 2
    bad = np.flatnonzero(sided & ((w_in != 1) | (w_out != 0)))
    if not len(bad):
        return None
    labels = trimesh.graph.connected_component_labels(geom.face_adjacency, node_count=len(geom.faces))
    shells = int(labels.max()) + 1
    pairs = set()
    if shells > 1:
        probe = np.concatenate([inner[bad], outer[bad]])
        owner = np.concatenate([labels[bad], labels[bad]])
        for k in range(shells):
            shell = trimesh.Trimesh(geom.vertices, geom.faces[labels == k], process=False)
            shell.remove_unreferenced_vertices()
            try:
                around = np.asarray(_manifold(shell, middle).winding_number(probe)) != 0
            except Exception:
                continue
            pairs |= {(int(j), k) for j in np.unique(owner[around & (owner != k)])}
    found = {j for j, _ in pairs}
    pairs |= {(int(j), int(j)) for j in np.unique(labels[bad]) if int(j) not in found}
    return Overlap(len(bad), len(geom.faces), shells, tuple(sorted(pairs)))


def union_shells(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, Overlap | None]:
    """The solid an overlapping closed mesh encloses: the boolean union of its outward shells, less its cavities
    (inward shells), by ``trimesh.boolean`` with the ``manifold`` engine (UVs are lost). Returns the union and
    what :func:`find_overlaps` finds on it (None: the repair worked; a shell that intersects itself stays)."""
    geom = welded(mesh)
    if check_solid(geom).inside_out:
        geom = flip_inside_out(geom)
    shells = geom.split(only_watertight=False)
    solids = [s for s in shells if s.volume > 0]
    cavities = [flip_inside_out(s) for s in shells if s.volume < 0]
    out = trimesh.boolean.union(solids, engine="manifold") if len(solids) > 1 else solids[0]
    if cavities:
        out = trimesh.boolean.difference([out, *cavities], engine="manifold")
    return out, find_overlaps(out)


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
