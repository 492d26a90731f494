"""JSON-schema validation with errors that name the field, shared by scene files and dataset configs."""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path
from typing import Any


@functools.lru_cache(maxsize=None)
def _validator(schema_path: str):
    import jsonschema

    return jsonschema.Draft202012Validator(json.loads(Path(schema_path).read_text()))


def field_path(path) -> str:
    """``objects[0].mesh`` style path of a jsonschema error location (``<root>`` for the top level)."""
    parts: list[str] = []
    for p in path:
        parts.append(f"[{p}]" if isinstance(p, int) else (("." if parts else "") + str(p)))
    return "".join(parts) or "<root>"


def first_error(schema_path: Path, data: Any) -> str | None:
    """``"field 'a.b': message"`` for the first violation (in document order), or None if ``data`` is valid."""
    errors = sorted(_validator(str(schema_path)).iter_errors(data), key=lambda e: [str(p) for p in e.absolute_path])
    if not errors:
        return None
    return f"field '{field_path(errors[0].absolute_path)}': {errors[0].message}"


def first_non_finite(value: Any, path: str = "") -> tuple[str, float] | None:
    """(field path such as ``lights[0].position[1]``, value) of the first NaN or infinite number, or None.

    JSON Schema's ``number`` admits NaN (JSON ``NaN``, YAML ``.nan``), and a NaN silently removes what it
    places (a light at a NaN position vanishes), so scene files and configs are checked for them too.
    """
    if isinstance(value, float) and not math.isfinite(value):
        return path, value
    if isinstance(value, dict):
        items = ((f"{path}.{k}" if path else str(k), v) for k, v in value.items())
    elif isinstance(value, (list, tuple)):
        items = ((f"{path}[{i}]", v) for i, v in enumerate(value))
    else:
        return None
    for p, v in items:
        found = first_non_finite(v, p)
        if found:
            return found
    return None
