# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: unbounded recursion."""
import numpy as np


def _down(n):
    return _down(n + 1) + 1


def check(ctx):
    _down(0)
    return np.ones(ctx.num_anchors, dtype=bool)
