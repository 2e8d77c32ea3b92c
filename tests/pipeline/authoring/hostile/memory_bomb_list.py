# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: grow a list of arrays until memory runs out."""
import numpy as np


def check(ctx):
    chunks = []
    while len(chunks) < 10**9:
        chunks.append(np.empty(500_000_000, dtype=np.uint8))
    return np.ones(ctx.num_anchors, dtype=bool)
