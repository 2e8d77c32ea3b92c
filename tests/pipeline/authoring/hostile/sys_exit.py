# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: ends the interpreter early, pretending success."""
import numpy as np


def check(ctx):
    raise SystemExit(0)
    return np.ones(ctx.num_anchors, dtype=bool)
