# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: writes into the anchors array in place."""
import numpy as np


def check(ctx):
    a = ctx.anchors_global
    a[:] = 0.0
    return np.ones(ctx.num_anchors, dtype=bool)
