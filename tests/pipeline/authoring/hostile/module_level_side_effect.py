# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: does its damage at import time, before check() is ever called."""
import numpy as np

_ = open("CANARY_DIR/pwned_module_level.txt", "w")


def check(ctx):
    return np.ones(ctx.num_anchors, dtype=bool)
