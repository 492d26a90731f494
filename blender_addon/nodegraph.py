"""Instantiate a declarative shader node graph (see ``shaders/thickness_nodes.json``)."""

from __future__ import annotations

import json
from pathlib import Path

from . import compat


def build_material(graph_path: Path, name: str | None = None):
    """Create a material whose node tree is the graph described in ``graph_path``."""
    graph = json.loads(Path(graph_path).read_text())
    mat = compat.new_node_material(name or graph["name"])
    tree = mat.node_tree
    nodes = {}
    for key, spec in graph["nodes"].items():
        node = tree.nodes.new(spec["type"])
        node.name = key
        if "operation" in spec:
            node.operation = spec["operation"]
        for socket, value in spec.get("inputs", {}).items():
            node.inputs[int(socket) if socket.isdigit() else socket].default_value = value
        nodes[key] = node
    for src, out, dst, inp in graph["links"]:
        tree.links.new(nodes[src].outputs[out], nodes[dst].inputs[inp])
    return mat
