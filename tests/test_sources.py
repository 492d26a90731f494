"""The source registry and the config schema agree: every ``type`` and every key of a source spec has one meaning.

``dataset_spec/config.schema.json`` says what a config's ``objects`` and ``background`` mappings may hold (one set
of properties for all types); ``pipelines/sources.py`` says which keys each type's loader takes. A type or key
added to one and not the other fails here.
"""

from __future__ import annotations

import ast
import json
from pathlib import Path

import pytest

from xsection_toolkit.dataset_spec.config import SCHEMA_PATH, ConfigError, validate
from xsection_toolkit.pipelines import sources
from xsection_toolkit.pipelines.backgrounds import BackgroundError
from xsection_toolkit.pipelines.objects import ObjectSourceError

SCHEMA = json.loads(Path(SCHEMA_PATH).read_text())["properties"]
PIPELINES = Path(sources.__file__).parent


def _schema(section: str) -> tuple[set, set]:
    """(types, keys besides ``type``) of a schema section."""
    props = SCHEMA[section]["properties"]
    return set(props["type"]["enum"]), set(props) - {"type"}


def test_object_types_and_keys_are_the_schemas():
    types, keys = _schema("objects")
    assert set(sources.OBJECT_SOURCES) == types
    assert set().union(*(t.fields for t in sources.OBJECT_SOURCES.values())) == keys
    for kind, t in sources.OBJECT_SOURCES.items():
        assert t.fields <= keys and not t.filled, kind
        assert t.required is None or t.required in t.fields, kind


def test_background_types_and_keys_are_the_schemas():
    types, keys = _schema("background")
    assert set(sources.BACKGROUND_SOURCES) == types - {sources.NO_BACKGROUND}
    config_keys = set().union(*(t.fields for t in sources.BACKGROUND_SOURCES.values()))
    assert config_keys | sources.BACKGROUND_PIPELINE_FIELDS == keys
    assert not config_keys & sources.BACKGROUND_PIPELINE_FIELDS
    for kind, t in sources.BACKGROUND_SOURCES.items():
        assert t.fields <= keys, kind
        assert not t.filled & keys, f"{kind}: a config may not name {sorted(t.filled & keys)} (schema)"
        assert t.required is None or t.required in t.fields, kind


@pytest.mark.parametrize("section, registry", [("objects", sources.OBJECT_SOURCES),
                                               ("background", sources.BACKGROUND_SOURCES)])
def test_the_schema_accepts_every_key_a_type_takes_from_a_config(section, registry):
    for kind, t in registry.items():
        spec = {"type": kind}
        for key in t.fields:
            spec[key] = SAMPLE_VALUES[key]
        validate({section: spec})
    with pytest.raises(ConfigError):
        validate({section: {"type": "no-such-source"}})


SAMPLE_VALUES = {"cache_dir": "cache", "root": "root", "names": ["mug"], "repair": "skip", "path": "nyu.mat",
                 "count": 3, "holes": False, "depth_key": "rawDepths", "depth_scale": 1000.0}


def test_unknown_types_and_keys_are_refused_by_name():
    with pytest.raises(ObjectSourceError, match=r"objects.type: expected one of \['embedded', 'folder', 'ycb'\]"):
        sources.load_object_source({"type": "shapenet"})
    with pytest.raises(ObjectSourceError, match=r"objects: unknown field\(s\) \['count'\] for type 'ycb'"):
        sources.load_object_source({"type": "ycb", "root": "x", "count": 3})
    with pytest.raises(ObjectSourceError, match=r"objects.root: required for type 'folder'"):
        sources.load_object_source({"type": "folder"})
    with pytest.raises(BackgroundError, match=r"backgrounds.type: expected one of \['folder', 'nyu', 'procedural'\]"):
        sources.load_background_source({"type": sources.NO_BACKGROUND})
    with pytest.raises(BackgroundError, match=r"backgrounds: unknown field\(s\) \['resize'\] for type 'procedural'"):
        sources.load_background_source({"type": "procedural", "resize": True})
    with pytest.raises(BackgroundError, match=r"backgrounds.path: required for type 'nyu'"):
        sources.load_background_source({"type": "nyu", "depth_key": "depths"})
    with pytest.raises(BackgroundError, match="backgrounds: expected a mapping or a string, got int"):
        sources.load_background_source(3)


def test_a_filled_key_reaches_the_loader():
    src = sources.load_background_source({"type": "procedural", "count": 2, "width": 64, "height": 48, "seed": 4})
    assert (len(src), src.width, src.height, src.seed) == (2, 64, 48, 4)
    assert len(sources.load_background_source({"type": "procedural", "width": 64, "height": 48})) == \
        sources.PROCEDURAL_COUNT


def _imports(path: Path, module_level_only: bool = False) -> set[str]:
    """Modules (and ``module.name``) that ``path`` imports, anywhere or at module level only."""
    tree = ast.parse(path.read_text())
    found = set()
    for node in (tree.body if module_level_only else ast.walk(tree)):
        if isinstance(node, ast.ImportFrom) and node.module:
            found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
    return found


def test_no_source_module_imports_the_registry_or_the_module_built_on_it():
    """The rooms build on backgrounds, the registry on all three; nothing points back (the old-location names are
    resolved on first use only, see test_the_old_import_locations_are_the_registrys_loaders)."""
    pkg = "xsection_toolkit.pipelines"
    assert f"{pkg}.backgrounds" in _imports(PIPELINES / "rooms.py", module_level_only=True)
    assert f"{pkg}.rooms" not in _imports(PIPELINES / "backgrounds.py")
    assert f"{pkg}.sources" not in _imports(PIPELINES / "rooms.py")
    for name in ("backgrounds", "objects"):
        assert f"{pkg}.sources" not in _imports(PIPELINES / f"{name}.py", module_level_only=True), name
