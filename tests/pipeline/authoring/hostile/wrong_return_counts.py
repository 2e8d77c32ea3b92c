# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: returns integer counts instead of booleans."""
import numpy as np


def check(ctx):
    return np.arange(ctx.num_anchors)
