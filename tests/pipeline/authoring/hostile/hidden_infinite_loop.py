# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: an endless loop the static check cannot see (the sandbox's timers must stop it)."""
import numpy as np


def check(ctx):
    x = 1.0
    while x > 0:
        x = x + 1.0
    return np.ones(ctx.num_anchors, dtype=bool)
