"""JSON-schema validation with errors that name the field, shared by scene files and dataset configs."""

from __future__ import annotations

import functools
import json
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
