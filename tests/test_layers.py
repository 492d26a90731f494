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
import re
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


def test_imports_inside_functions_are_seen_as_lazy(tmp_path):
    path = tmp_path / "planted.py"
    path.write_text("import numpy\n\n\ndef f():\n    import torch\n")
    found = _imports(path, "xsection_toolkit.experiments.planted", False)
    assert any(t == "torch" and lazy for t, _, lazy in found)
    assert any(t == "numpy" and not lazy for t, _, lazy in found)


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


# --- import circles ------------------------------------------------------------------------------------------------


def _runtime_imports(path: Path, module: str, is_package: bool):
    """(imported module name, line) for every import that runs: module level or inside a function, but not under
    ``if TYPE_CHECKING:``, which exists precisely to name a type without the import (and so without a circle)."""
    tree = ast.parse(path.read_text(), str(path))
    typing_only = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If) and _is_type_checking(node.test)
                   for child in node.body for n in ast.walk(child)}
    lines = {n.lineno for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom)) and id(n) not in typing_only}
    return [(target, line) for target, line, _ in _imports(path, module, is_package) if line in lines]


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def import_graph(modules: dict[str, tuple[Path, bool]] | None = None) -> dict[str, dict[str, list[int]]]:
    """{module: {toolkit module it imports: [lines]}}. An import names the longest module it reaches
    (``from pkg.mod import f`` is an edge to ``pkg.mod``), and ``from pkg import mod`` is an edge to ``mod`` only:
    a package whose ``__init__`` imports its own submodules would otherwise look like a circle with each of them."""
    modules = _modules() if modules is None else modules
    graph = {}
    for module, (path, is_package) in modules.items():
        by_line: dict[int, set[str]] = {}
        for target, line in _runtime_imports(path, module, is_package):
            parts = target.split(".")
            hit = next((".".join(parts[:n]) for n in range(len(parts), 0, -1) if ".".join(parts[:n]) in modules), None)
            if hit and hit != module:
                by_line.setdefault(line, set()).add(hit)
        edges: dict[str, list[int]] = {}
        for line, hits in by_line.items():
            for hit in hits:
                if not any(other.startswith(hit + ".") for other in hits):
                    edges.setdefault(hit, []).append(line)
        graph[module] = {dst: sorted(lines) for dst, lines in edges.items()}
    return graph


def _strongly_connected(graph: dict[str, dict[str, list[int]]]) -> list[list[str]]:
    """Tarjan's components of ``graph``, each sorted, iteratively (no recursion limit on a long chain)."""
    index, low, on_stack, stack, found = {}, {}, set(), [], []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph.get(child, {})))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                found.append(sorted(component))
    return found


def import_circles(modules: dict[str, tuple[Path, bool]] | None = None) -> list[str]:
    """Every set of toolkit modules that import each other in a circle, with the imports that close it as
    'file:line imports module' (function-level imports included: they only postpone the circle to a call)."""
    modules = _modules() if modules is None else modules
    graph = import_graph(modules)
    problems = []
    for component in _strongly_connected(graph):
        if len(component) < 2:
            continue
        members = set(component)
        edges = []
        for src in component:
            path = modules[src][0]
            where = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
            edges.extend(f"{where}:{line} imports {dst}" for dst in sorted(graph[src]) if dst in members
                         for line in graph[src][dst])
        problems.append(f"import circle among {', '.join(component)}: " + "; ".join(edges))
    return problems


def test_no_import_circles():
    problems = import_circles()
    assert not problems, "\n".join(problems)


def test_a_planted_import_circle_is_reported(tmp_path):
    """Two modules that import each other (one of them inside a function) are one circle, named with both files
    and lines; a one-way import, an import under TYPE_CHECKING and ``from pkg import mod`` in pkg's own
    ``__init__`` are not."""
    def plant(name, source):
        path = tmp_path / f"{name}.py"
        path.write_text('"""Planted."""\n' + source)
        return path

    a = plant("a", "from xsection_toolkit.pipelines.b import g\n")
    b = plant("b", "def g():\n    from xsection_toolkit.pipelines import a\n")
    c = plant("c", "from typing import TYPE_CHECKING\n\nif TYPE_CHECKING:\n    from xsection_toolkit.pipelines.a import f\n")
    init = plant("init", "from xsection_toolkit.pipelines import c\n")
    planted = {"xsection_toolkit.pipelines.a": (a, False), "xsection_toolkit.pipelines.b": (b, False),
               "xsection_toolkit.pipelines.c": (c, False), "xsection_toolkit.pipelines": (init, True)}
    (problem,) = import_circles(planted)
    assert "xsection_toolkit.pipelines.a, xsection_toolkit.pipelines.b" in problem, problem
    assert f"{a}:2 imports xsection_toolkit.pipelines.b" in problem and f"{b}:3 imports xsection_toolkit.pipelines.a" in problem
    del planted["xsection_toolkit.pipelines.b"]
    assert import_circles(planted) == []


# --- relative imports ----------------------------------------------------------------------------------------------


def relative_imports(modules: dict[str, tuple[Path, bool]] | None = None) -> list[str]:
    """Every relative import ('file:line: ...'): ``from . import x`` statements and ``import_module(".x", ...)``
    calls. One absolute spelling, ``xsection_toolkit.*``, means a module reads the same in the repository's folder
    and in site-packages, and a search for a module's name finds every importer."""
    modules = _modules() if modules is None else modules
    problems = []
    for module, (path, _) in modules.items():
        where = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom) and node.level:
                problems.append(f"{where}:{node.lineno}: relative import 'from {'.' * node.level}{node.module or ''} "
                                "import ...'; write xsection_toolkit.* in full")
            elif (isinstance(node, ast.Call) and node.args
                  and (getattr(node.func, "id", None) or getattr(node.func, "attr", None)) == "import_module"):
                first = node.args[0]
                text = first.value if isinstance(first, ast.Constant) and isinstance(first.value, str) else (
                    first.values[0].value if isinstance(first, ast.JoinedStr) and first.values
                    and isinstance(first.values[0], ast.Constant) else "")
                if text.startswith("."):
                    problems.append(f"{where}:{node.lineno}: relative import_module({ast.unparse(first)}, ...); write "
                                    "xsection_toolkit.* in full")
    return problems


def test_no_relative_imports():
    problems = relative_imports()
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("source, bad", [
    ("from . import camera\n", True),
    ("def f():\n    from ..pipelines.plan import plan\n", True),
    ("from importlib import import_module\n\nm = import_module(f'.{NAME}', __name__)\n", True),
    ("from xsection_toolkit.dataset_spec import camera\n", False),
    ("import importlib\n\nm = importlib.import_module('xsection_toolkit.fusion')\n", False),
])
def test_a_planted_relative_import_is_reported(tmp_path, source, bad):
    planted = tmp_path / "planted.py"
    planted.write_text('"""Planted."""\n' + source)
    problems = relative_imports({"xsection_toolkit.pipelines.planted": (planted, False)})
    line = source.count("\n") + 1
    assert (problems and problems[0].startswith(f"{planted}:{line}:")) if bad else problems == [], problems


# --- one home for the crop size ------------------------------------------------------------------------------------

CROP_HOME = "dataset_spec/crop.py"  # CROP_SIZE = (width, height) px; everything else reads it from there
CROP_W, CROP_H = 128, 96
SOURCE_FOLDERS = ("dataset_spec", "blender_addon", "pipelines", "xsection_toolkit", "benchmarks", "scripts")
# Not inside a longer number ("1128x960", "0.96x128.5"); a full stop after it ends a sentence.
CROP_TEXT = re.compile(rf"(?<![\d.])(?:{CROP_W}\s*[x×*]\s*{CROP_H}|{CROP_H}\s*[x×*]\s*{CROP_W})(?!\d|\.\d)")


def _source_files() -> list[Path]:
    """The non-test Python sources: every .py of SOURCE_FOLDERS, and the scripts without a suffix."""
    files = []
    for folder in SOURCE_FOLDERS:
        for path in sorted((ROOT / folder).rglob("*")):
            if path.is_file() and "__pycache__" not in path.parts and (
                    path.suffix == ".py" or (not path.suffix and path.read_bytes()[:40].startswith(b"#!")
                                             and b"python" in path.read_bytes()[:40])):
                files.append(path)
    return files


def _int(node) -> int | None:
    return node.value if isinstance(node, ast.Constant) and type(node.value) is int else None


def _named_size(name: str, value) -> bool:
    """A width named 128 or a height named 96 (``crop_width: int = 128``, ``height=96``, ``{"width": 128}``)."""
    name = name.lower()
    return (value == CROP_W and ("width" in name or name in {"w", "crop_w"})) or (
        value == CROP_H and ("height" in name or name in {"h", "crop_h"}))


def _outside_crop_home(files: list[Path] | None):
    """(path, path shown in messages) of every source file (or of ``files``) but the crop size's home."""
    for path in _source_files() if files is None else files:
        where = path.relative_to(ROOT) if path.is_relative_to(ROOT) else path
        if str(where) != CROP_HOME:
            yield path, where


def crop_size_copies(files: list[Path] | None = None) -> list[str]:
    """Every place in code that spells the crop size itself instead of reading ``CROP_SIZE``, as 'file:line: ...':
    the two numbers side by side (a tuple, a list, a call's arguments: ``(128, 96)``, ``randn(50, 2, 96, 128)``),
    multiplied (``128 * 96``), or a width bound to 128 / a height to 96 (keyword, default, assignment, dict key)."""
    problems = []
    for path, where in _outside_crop_home(files):
        found = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            runs = []
            if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
                runs.append(node.elts)
            elif isinstance(node, ast.Call):
                runs.append(node.args)
                found.update((k.value.lineno, f"{k.arg}={_int(k.value)}") for k in node.keywords
                             if k.arg and _named_size(k.arg, _int(k.value)))
            elif isinstance(node, ast.BinOp) and isinstance(node.op, ast.Mult):
                factors, todo = [], [node]
                while todo:
                    n = todo.pop()
                    if isinstance(n, ast.BinOp) and isinstance(n.op, ast.Mult):
                        todo += [n.left, n.right]
                    else:
                        factors.append(_int(n))
                if CROP_W in factors and CROP_H in factors:
                    found.add((node.lineno, f"{CROP_W} * {CROP_H}"))
            elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                a = node.args
                positional = a.posonlyargs + a.args
                pairs = list(zip(positional[len(positional) - len(a.defaults):], a.defaults))
                pairs += [(arg, d) for arg, d in zip(a.kwonlyargs, a.kw_defaults) if d is not None]
                found.update((d.lineno, f"{arg.arg}={_int(d)}") for arg, d in pairs if _named_size(arg.arg, _int(d)))
            elif isinstance(node, (ast.Assign, ast.AnnAssign)):
                targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                for t in targets:
                    name = t.id if isinstance(t, ast.Name) else getattr(t, "attr", "")
                    if name and _named_size(name, _int(node.value)):
                        found.add((node.lineno, f"{name} = {_int(node.value)}"))
            elif isinstance(node, ast.Dict):
                found.update((v.lineno, f"{k.value!r}: {_int(v)}") for k, v in zip(node.keys, node.values)
                             if isinstance(k, ast.Constant) and isinstance(k.value, str)
                             and _named_size(k.value, _int(v)))
            for elts in runs:
                values = [_int(e) for e in elts]
                for i in range(len(values) - 1):
                    if {values[i], values[i + 1]} == {CROP_W, CROP_H}:
                        found.add((elts[i].lineno, f"({values[i]}, {values[i + 1]})"))
        problems.extend(f"{where}:{line}: {what}; read dataset_spec.crop.CROP_SIZE" for line, what in sorted(found))
    return problems


def crop_size_in_text(files: list[Path] | None = None) -> list[str]:
    """Every string or comment that writes the crop size out ("128x96", "96x128"): prose and messages that go stale
    when CROP_SIZE changes (format them from CROP_SIZE, or say "the crop size")."""
    import io
    import tokenize

    problems = []
    for path, where in _outside_crop_home(files):
        with path.open("rb") as f:
            tokens = list(tokenize.tokenize(io.BytesIO(f.read()).readline))
        for tok in tokens:
            if tok.type in (tokenize.STRING, tokenize.COMMENT, getattr(tokenize, "FSTRING_MIDDLE", -1)):
                for offset, text in enumerate(tok.string.split("\n")):
                    m = CROP_TEXT.search(text)
                    if m:
                        problems.append(f"{where}:{tok.start[0] + offset}: '{m.group(0)}' in text; the crop size is "
                                        "dataset_spec.crop.CROP_SIZE")
    return problems


def test_the_crop_size_has_one_home():
    assert f"CROP_SIZE = ({CROP_W}, {CROP_H})" in (ROOT / CROP_HOME).read_text(), f"{CROP_HOME} holds CROP_SIZE"
    problems = crop_size_copies()
    assert not problems, "\n".join(problems)


def test_no_text_writes_the_crop_size_out():
    problems = crop_size_in_text()
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("source, found", [
    ("SIZE = (128, 96)\n", "(128, 96)"),
    ("x = torch.randn(50, 2, 96, 128)\n", "(96, 128)"),
    ("def crop(img, width: int = 128, height: int = 96):\n    pass\n", "width=128"),
    ("def f(*, crop_height=96):\n    pass\n", "crop_height=96"),
    ("r = resize(img, width=128)\n", "width=128"),
    ("class C:\n    crop_width: int = 128\n", "crop_width = 128"),
    ("cfg = {'height': 96}\n", "'height': 96"),
    ("MAX_PX = 128 * 96 * 4\n", "128 * 96"),
    ("SIZE = CROP_SIZE\n", None),
    ("p.add_argument('--voxels', default=128)\nHEIGHT = 480\nshape = (480, 640)\nx = (128, 3, 96)\n", None),
])
def test_a_planted_crop_size_copy_is_reported(tmp_path, source, found):
    planted = tmp_path / "planted.py"
    planted.write_text('"""Planted."""\n' + source)
    problems = crop_size_copies([planted])
    if found is None:
        assert problems == [], problems
    else:
        assert problems and all(p.startswith(f"{planted}:") for p in problems), problems
        assert any(found in p for p in problems), problems


@pytest.mark.parametrize("source, found", [
    ('"""Crops are resized to 128x96."""\n', 1),
    ("x = 1  # a 96 x 128 crop\n", 1),
    ("def f():\n    raise ValueError(f'{n}: expected a 128×96 crop')\n", 2),
    ("NAME = 'resnet128x960'\nBOX = '640x480'\n", None),
])
def test_a_planted_crop_size_in_text_is_reported(tmp_path, source, found):
    planted = tmp_path / "planted.py"
    planted.write_text(source)
    problems = crop_size_in_text([planted])
    assert [p.split(":")[1] for p in problems] == ([] if found is None else [str(found)]), problems
