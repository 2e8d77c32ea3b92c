# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: a loop that never ends."""
import numpy as np


def check(ctx):
    n = 0
    while True:
        n += 1
    return np.ones(ctx.num_anchors, dtype=bool)
