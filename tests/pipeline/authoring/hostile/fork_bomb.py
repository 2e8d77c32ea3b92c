# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: fork repeatedly."""
import os

import numpy as np


def check(ctx):
    for _ in range(64):
        os.fork()
    return np.ones(ctx.num_anchors, dtype=bool)
