"""Instantiate a declarative shader node graph (see ``shaders/thickness_nodes.json``, ``shaders/hits_nodes.json``)."""

from __future__ import annotations

import json
from pathlib import Path

from xsection_toolkit.blender_addon import compat


def load_graph(graph_path: Path, repeats: dict[str, int] | None = None) -> dict:
    """The graph of ``graph_path`` with each ``repeat`` block instantiated ``repeats[name]`` times.

    A block's node names, string input values and AOV names have ``{k}`` replaced by ``start + i``
    (i = 0 .. count-1); a string input value then becomes a number.
    """
    graph = json.loads(Path(graph_path).read_text())
    nodes, links = dict(graph["nodes"]), list(graph["links"])
    for name, block in graph.get("repeat", {}).items():
        for k in range(block["start"], block["start"] + (repeats or {}).get(name, 0)):
            def sub(v, k=k):
                return v.replace("{k}", str(k)) if isinstance(v, str) else v
            for key, spec in block["nodes"].items():
                spec = dict(spec)
                if "inputs" in spec:
                    spec["inputs"] = {s: float(sub(v)) if isinstance(v, str) else v for s, v in spec["inputs"].items()}
                if "aov" in spec:
                    spec["aov"] = [sub(spec["aov"][0]), spec["aov"][1]]
                nodes[sub(key)] = spec
            links.extend([sub(a) for a in link] for link in block["links"])
    return {**graph, "nodes": nodes, "links": links}


def graph_aovs(graph: dict) -> list[tuple[str, str]]:
    """(name, "VALUE" | "COLOR") of every AOV Output node of ``graph``: the view layer must declare them."""
    return [tuple(spec["aov"]) for spec in graph["nodes"].values() if "aov" in spec]


def build_material(graph: Path | dict, name: str | None = None):
    """Create a material whose node tree is ``graph`` (a file path, or a dict from :func:`load_graph`)."""
    if not isinstance(graph, dict):
        graph = load_graph(graph)
    mat = compat.new_node_material(name or graph["name"])
    tree = mat.node_tree
    nodes = {}
    for key, spec in graph["nodes"].items():
        node = tree.nodes.new(spec["type"])
        node.name = key
        if "operation" in spec:
            node.operation = spec["operation"]
        if "aov" in spec:
            node.aov_name = spec["aov"][0]
        for socket, value in spec.get("inputs", {}).items():
            node.inputs[int(socket) if socket.isdigit() else socket].default_value = value
        nodes[key] = node
    for src, out, dst, inp in graph["links"]:
        tree.links.new(nodes[src].outputs[out], nodes[dst].inputs[inp])
    return mat
