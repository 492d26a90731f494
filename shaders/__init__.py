"""Shader descriptions instantiated by the render core (see README.md in this folder)."""

from pathlib import Path

SHADER_DIR = Path(__file__).resolve().parent
THICKNESS_GRAPH = SHADER_DIR / "thickness_nodes.json"

# Object indices are packed as front + ID_STRIDE * exit in one float channel (exact below 2**24).
ID_STRIDE = 1024
# All-hits graph (amodal masks, multi-layer thickness): its repeat blocks are instantiated per render.
HITS_GRAPH = SHADER_DIR / "hits_nodes.json"
