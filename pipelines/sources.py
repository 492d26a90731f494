"""Object and background sources by ``type``: the one registry behind a config's ``objects`` and ``background``.

Each ``type`` maps to a :class:`SourceType`: the loader, the keys a spec of that type may hold, and the one it
must hold. The source modules (:mod:`~xsection_toolkit.pipelines.objects`,
:mod:`~xsection_toolkit.pipelines.backgrounds` and :mod:`~xsection_toolkit.pipelines.rooms`) know nothing of
this module, so no two of them import each other; a new source is a loader in its module, one entry here, and its
``type`` and keys in ``dataset_spec/config.schema.json`` (``tests/test_sources.py`` holds the two together).

The keys are the config's (the schema's ``objects`` / ``background`` properties, which every type shares), with
two differences on the background side: :data:`BACKGROUND_PIPELINE_FIELDS` are read by the pipeline before the
source is made, and a type's ``filled`` keys are keyword arguments that a pipeline fills from elsewhere in the
config (the rooms' size and seed from ``image`` and ``seed``) or that only a caller in Python passes (``K``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from xsection_toolkit.pipelines.backgrounds import BackgroundError, BackgroundSource, FolderBackgrounds, NYUBackgrounds
from xsection_toolkit.pipelines.objects import (
    ObjectModel,
    ObjectSourceError,
    embedded_objects,
    looks_like_ycb,
    mesh_folder_objects,
    require_folder,
    ycb_objects,
)
from xsection_toolkit.pipelines.rooms import ProceduralBackgrounds

#: Frames of a procedural source whose spec does not say ``count``.
PROCEDURAL_COUNT = 1000
#: ``background`` keys of the config that the pipeline reads itself (``resize``: fit smaller frames to the camera).
BACKGROUND_PIPELINE_FIELDS = frozenset({"resize"})
#: The ``background.type`` of a config without backgrounds: the pipeline makes no source.
NO_BACKGROUND = "none"


@dataclass(frozen=True)
class SourceType:
    """One ``type`` of object or background source.

    Attributes
    ----------
    load : callable
        ``load(args)`` -> the source, with ``args`` the spec without ``type`` (a copy the loader may change).
    fields : frozenset of str
        The keys a config's spec of this type may hold besides ``type``.
    required : str or None
        The key it must hold.
    filled : frozenset of str
        Further keyword arguments the loader takes that no config names (see the module docstring).
    """

    load: Callable[[dict], Any]
    fields: frozenset[str]
    required: str | None = None
    filled: frozenset[str] = frozenset()

    @property
    def accepted(self) -> frozenset[str]:
        """Every key a spec of this type may hold besides ``type``."""
        return self.fields | self.filled


# ``repair`` is the dataset's mesh policy (objects.check_models), not part of where the objects come from: every
# type accepts it and no loader reads it.
OBJECT_SOURCES: dict[str, SourceType] = {
    "embedded": SourceType(lambda a: embedded_objects(a.get("cache_dir"), a.get("names")),
                           frozenset({"cache_dir", "names", "repair"})),
    "ycb": SourceType(lambda a: ycb_objects(Path(a["root"]), a.get("names")),
                      frozenset({"root", "names", "repair"}), required="root"),
    "folder": SourceType(lambda a: mesh_folder_objects(Path(a["root"]), a.get("names")),
                         frozenset({"root", "names", "repair"}), required="root"),
}

BACKGROUND_SOURCES: dict[str, SourceType] = {
    "procedural": SourceType(lambda a: ProceduralBackgrounds(**{"count": PROCEDURAL_COUNT, **a}),
                             frozenset({"count", "holes"}), filled=frozenset({"width", "height", "seed", "K"})),
    "nyu": SourceType(lambda a: NYUBackgrounds(Path(a.pop("path")), **a),
                      frozenset({"path", "depth_key"}), required="path", filled=frozenset({"K"})),
    "folder": SourceType(lambda a: FolderBackgrounds(Path(a.pop("root")), **a),
                         frozenset({"root", "depth_scale"}), required="root", filled=frozenset({"K"})),
}


def _source_type(spec: Any, registry: dict[str, SourceType], section: str, error: type[Exception]) -> str:
    """The ``type`` of a mapping ``spec``, after checking it is known and every key is accepted for it."""
    if not isinstance(spec, dict):
        raise error(f"{section}: expected a mapping or a string, got {type(spec).__name__}")
    kind = spec.get("type")
    if kind not in registry:
        raise error(f"{section}.type: expected one of {sorted(registry)}, got {kind!r}")
    extra = set(spec) - registry[kind].accepted - {"type"}
    if extra:
        raise error(f"{section}: unknown field(s) {sorted(extra)} for type {kind!r}")
    return kind


def _load(spec: dict, kind: str, registry: dict[str, SourceType], section: str, error: type[Exception]):
    required = registry[kind].required
    if required is not None and required not in spec:
        raise error(f"{section}.{required}: required for type {kind!r}")
    return registry[kind].load({k: v for k, v in spec.items() if k != "type"})


def load_object_source(spec: dict | str) -> list[ObjectModel]:
    """Objects from a spec.

    ``spec`` is a dict ``{"type": "embedded", "cache_dir": ...}``, ``{"type": "ycb", "root": ...}`` or
    ``{"type": "folder", "root": ...}``, each with an optional ``"names"`` list; or a string: ``"embedded"``,
    or a folder path (YCB layout detected, else any mesh folder). Errors are
    :class:`~xsection_toolkit.pipelines.objects.ObjectSourceError` naming the field.
    """
    if isinstance(spec, (str, os.PathLike)):
        if str(spec) == "embedded":
            return embedded_objects()
        root = require_folder(Path(spec), "object")
        return ycb_objects(root) if looks_like_ycb(root) else mesh_folder_objects(root)
    kind = _source_type(spec, OBJECT_SOURCES, "objects", ObjectSourceError)
    names = spec.get("names")
    if names is not None and (isinstance(names, str) or not all(isinstance(n, str) for n in names)):
        raise ObjectSourceError(f"objects.names: expected a list of names, got {names!r}")
    return _load(spec, kind, OBJECT_SOURCES, "objects", ObjectSourceError)


def load_background_source(spec: dict | str) -> BackgroundSource:
    """A background source from a spec.

    ``{"type": "procedural", "count": 1000, "width": 640, "height": 480, "K": None, "seed": 0, "holes": True}``,
    ``{"type": "nyu", "path": ".../nyu_depth_v2_labeled.mat", "depth_key": "depths"}`` or
    ``{"type": "folder", "root": ..., "depth_scale": 1000.0, "K": None}`` (only ``type`` and the path are
    required). A string is ``"procedural"`` (1000 frames), a ``.mat`` file or a folder. Errors are
    :class:`~xsection_toolkit.pipelines.backgrounds.BackgroundError` naming the field.
    """
    if isinstance(spec, (str, os.PathLike)):
        s = str(spec)
        if s == "procedural":
            return ProceduralBackgrounds(PROCEDURAL_COUNT)
        p = Path(s).expanduser()
        return NYUBackgrounds(p) if p.suffix.lower() == ".mat" else FolderBackgrounds(p)
    kind = _source_type(spec, BACKGROUND_SOURCES, "backgrounds", BackgroundError)
    return _load(spec, kind, BACKGROUND_SOURCES, "backgrounds", BackgroundError)
