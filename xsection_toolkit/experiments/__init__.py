"""Whole experiments on top of every other layer: the demo loop and the fusion evaluations (Table 3, Figure 8)."""
