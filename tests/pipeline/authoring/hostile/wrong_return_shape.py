# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: returns the wrong shape (K + 1 and 2-D)."""
import numpy as np


def check(ctx):
    return np.ones((ctx.num_anchors + 1, 2), dtype=bool)
