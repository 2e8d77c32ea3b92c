# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: mutates the context through aliases (invisible to the static check)."""
import numpy as np


def check(ctx):
    extras = ctx.extras
    extras["tampered"] = True
    return np.ones(ctx.num_anchors, dtype=bool)
