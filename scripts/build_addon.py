"""Build the Blender extension zip of the panel with Blender's own extension tool, then validate the zip.

    python scripts/build_addon.py OUT_DIR     # writes OUT_DIR/xsection_dataset-<version>.zip

Blender's ``--command extension build`` is a standalone script shipped inside Blender (and inside the
PyPI ``bpy`` wheel, ``<bpy>/<version>/scripts/addons_core/bl_pkg/cli/blender_ext.py``); this runs it with
the current interpreter, so no Blender executable is needed.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import tomllib
from pathlib import Path

SOURCE = Path(__file__).resolve().parents[1] / "blender_addon" / "panel"


def blender_ext_tool() -> Path:
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit("the bpy module is not installed: pip install bpy (or run this with Blender's Python)")
    roots = [Path(p) for p in spec.submodule_search_locations]
    found = sorted(p for r in roots for p in r.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not found:
        raise SystemExit(f"no blender_ext.py under {roots}: this bpy has no extension tool")
    return found[-1]


def run_tool(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(blender_ext_tool()), *args], capture_output=True, text=True,
                          check=False, timeout=120)


def build(out_dir: Path, source: Path = SOURCE) -> Path:
    """Build and validate; returns the zip's path. Raises SystemExit with the tool's message on failure."""
    manifest = tomllib.loads((source / "blender_manifest.toml").read_text())
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / f"{manifest['id']}-{manifest['version']}.zip"
    r = run_tool("build", "--source-dir", str(source), "--output-filepath", str(target))
    if r.returncode != 0 or not target.exists():
        raise SystemExit(f"extension build of {source} failed:\n{r.stdout}{r.stderr}")
    r = run_tool("validate", str(target))
    if r.returncode != 0:
        raise SystemExit(f"extension validate of {target} failed:\n{r.stdout}{r.stderr}")
    return target


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    print(f"wrote {build(Path(sys.argv[1]))} (built and validated with Blender's extension tool)")
