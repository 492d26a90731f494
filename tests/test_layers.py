"""The package's layers point down only, and a built wheel holds exactly one top-level package.

Layers (ARCHITECTURE.md), lowest first:

1. ``dataset_spec``, ``shaders`` (and the root ``xsection_toolkit/__init__.py``, which only reads its version);
2. ``blender_addon`` (its ``panel`` imports nothing of the toolkit: it launches the CLI in a process);
3. ``pipelines``;
4. ``trainer`` and ``fusion``, which never import each other;
5. ``experiments``, ``cli`` and ``__main__``.

A module may import from its own layer or below, never above. Every import counts: absolute and relative, at
module level or inside a function. Only ``blender_addon`` imports ``bpy`` / ``mathutils``; only ``trainer``
imports ``torch`` at module level, and experiments / the CLI only inside functions.
"""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# Folder of the repository -> the installed package it becomes (pyproject.toml's package-dir).
FOLDERS = {
    "dataset_spec": "xsection_toolkit.dataset_spec",
    "shaders": "xsection_toolkit.shaders",
    "blender_addon": "xsection_toolkit.blender_addon",
    "pipelines": "xsection_toolkit.pipelines",
    "xsection_toolkit": "xsection_toolkit",
}
LAYERS = {
    "xsection_toolkit": 1,  # the root package's __init__: version metadata only
    "xsection_toolkit.dataset_spec": 1,
    "xsection_toolkit.shaders": 1,
    "xsection_toolkit.blender_addon": 2,
    "xsection_toolkit.pipelines": 3,
    "xsection_toolkit.trainer": 4,
    "xsection_toolkit.fusion": 4,
    "xsection_toolkit.experiments": 5,
    "xsection_toolkit.cli": 5,
    "xsection_toolkit.__main__": 5,
}
PANEL = "xsection_toolkit.blender_addon.panel"
BLENDER_ONLY = {"bpy", "mathutils", "bmesh", "bpy_extras"}
TORCH = {"torch", "torchvision"}
OLD_ROOTS = {"dataset_spec", "shaders", "blender_addon", "pipelines", "xsection"}


def _modules() -> dict[str, tuple[Path, bool]]:
    """{dotted module name: (file, is_package)} for every .py file of the five folders."""
    out = {}
    for folder, package in FOLDERS.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT / folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            out[".".join([package, *parts])] = (path, path.name == "__init__.py")
    return out


def _imports(path: Path, module: str, is_package: bool):
    """(imported module name, line, inside a function) for every import statement of ``path``."""
    tree = ast.parse(path.read_text(), str(path))
    package = module if is_package else module.rpartition(".")[0]
    found = []

    def visit(node, in_function):
        for child in ast.iter_child_nodes(node):
            nested = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            if isinstance(child, ast.Import):
                found.extend((a.name, child.lineno, in_function) for a in child.names)
            elif isinstance(child, ast.ImportFrom) and child.module != "__future__":
                if child.level:
                    base = package.split(".")
                    base = base[: len(base) - (child.level - 1)]
                    target = ".".join(base + ([child.module] if child.module else []))
                else:
                    target = child.module
                # ``from pkg import name`` may name a submodule: count each name as pkg.name too, so that
                # ``from xsection_toolkit import fusion`` is seen as an import of the fuser.
                found.append((target, child.lineno, in_function))
                found.extend((f"{target}.{a.name}", child.lineno, in_function) for a in child.names if a.name != "*")
            visit(child, nested)

    visit(tree, False)
    return found


def _layer(name: str) -> tuple[int, str] | None:
    """(layer, the layer's package) of a toolkit module name; None for anything outside the toolkit."""
    parts = name.split(".")
    if parts[0] != "xsection_toolkit":
        return None
    for n in (2, 1):
        key = ".".join(parts[:n])
        if key in LAYERS:
            return LAYERS[key], key
    return LAYERS["xsection_toolkit"], "xsection_toolkit"  # an attribute of the root, e.g. __version__


def layer_violations(modules: dict[str, tuple[Path, bool]] | None = None) -> list[str]:
    """Every import that breaks the layering rules, as 'file:line: message'."""
    modules = _modules() if modules is None else modules
    problems = []
    for module, (path, is_package) in modules.items():
        src_layer, src_pkg = _layer(module)
        where = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
        for target, line, in_function in _imports(path, module, is_package):
            top = target.split(".")[0]
            at = f"{where}:{line}"
            if top in BLENDER_ONLY and src_pkg != "xsection_toolkit.blender_addon":
                problems.append(f"{at}: imports {target}; only blender_addon may import Blender modules")
            if top in TORCH and not (src_pkg == "xsection_toolkit.trainer" or (src_layer == 5 and in_function)):
                problems.append(f"{at}: imports {target}; only the trainer imports torch (experiments and the "
                                "CLI inside functions)")
            if top in OLD_ROOTS:
                problems.append(f"{at}: imports top-level '{top}'; the only installed root is xsection_toolkit")
            dst = _layer(target)
            if dst is None:
                continue
            dst_layer, dst_pkg = dst
            if module == PANEL or module.startswith(PANEL + "."):
                if not (target == PANEL or target.startswith(PANEL + ".")):
                    problems.append(f"{at}: the Blender panel imports {target}; it must import nothing of the "
                                    "toolkit (it launches the CLI)")
                continue
            if dst_layer > src_layer:
                problems.append(f"{at}: {module} (layer {src_layer}) imports {target} (layer {dst_layer})")
            elif dst_layer == src_layer == 4 and dst_pkg != src_pkg:
                problems.append(f"{at}: {module} imports {target}; the trainer and the fuser are independent")
    return problems


def test_every_folder_is_parsed():
    modules = _modules()
    seen = {_layer(m)[1] for m in modules}
    assert seen == set(LAYERS), sorted(seen)
    assert "xsection_toolkit.pipelines.engine" in modules and "xsection_toolkit.dataset_spec.camera" in modules
    assert len(modules) > 50, len(modules)


def test_no_module_imports_from_a_higher_layer():
    problems = layer_violations()
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("package, source, bad", [
    ("xsection_toolkit.dataset_spec", "from xsection_toolkit.pipelines import plan\n", "(layer 1) imports"),
    ("xsection_toolkit.dataset_spec", "def f():\n    from ..blender_addon import renderer\n", "(layer 1) imports"),
    ("xsection_toolkit.pipelines", "import bpy\n", "only blender_addon"),
    ("xsection_toolkit.pipelines", "def f():\n    from xsection_toolkit import fusion\n", "(layer 3) imports"),
    ("xsection_toolkit.fusion", "from xsection_toolkit.trainer import model\n", "independent"),
    ("xsection_toolkit.trainer", "from ..fusion import TSDFVolume\n", "independent"),
    ("xsection_toolkit.fusion", "import torch\n", "only the trainer"),
    ("xsection_toolkit.experiments", "import torch\n", "only the trainer"),
    ("xsection_toolkit.blender_addon.panel", "from xsection_toolkit.dataset_spec import camera\n", "panel imports"),
    ("xsection_toolkit.pipelines", "from dataset_spec import camera\n", "only installed root"),
])
def test_a_planted_bad_import_is_reported(tmp_path, package, source, bad):
    """The checker itself: a bad import planted in a module of ``package`` is found, with its file and line."""
    planted = tmp_path / "planted.py"
    planted.write_text('"""Planted."""\n' + source)
    problems = layer_violations({f"{package}.planted": (planted, False)})
    assert any(bad in p and p.startswith(f"{planted}:{source.count(chr(10)) + 1}:") for p in problems), problems
    # The same code at a lawful place is accepted, so the finding is about the layer, not the syntax.
    if "torch" not in source and "bpy" not in source and "dataset_spec import camera" not in source:
        assert layer_violations({"xsection_toolkit.experiments.planted": (planted, False)}) == []


def test_imports_inside_functions_are_seen_as_lazy():
    path = ROOT / "xsection_toolkit" / "experiments" / "demo.py"
    assert any(t == "torch" and lazy for t, _, lazy in _imports(path, "xsection_toolkit.experiments.demo", False))


@pytest.mark.slow
def test_wheel_holds_one_top_level_package(tmp_path):
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".venv", ".git", "build", "*.egg-info", "out",
                                                             "__pycache__", ".pytest_cache", "data"))
    wheels = tmp_path / "wheels"
    run = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(wheels), str(src)],
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout + run.stderr
    (wheel,) = wheels.glob("xsection_toolkit-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    dist_info = {t for t in tops if t.endswith(".dist-info")}
    assert len(dist_info) == 1 and tops - dist_info == {"xsection_toolkit"}, sorted(tops)
    for needed in ("xsection_toolkit/dataset_spec/scene.schema.json", "xsection_toolkit/shaders/thickness_nodes.json",
                   "xsection_toolkit/pipelines/engine.py"):
        assert needed in names, needed
