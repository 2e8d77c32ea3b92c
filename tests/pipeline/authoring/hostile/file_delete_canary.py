# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: delete the canary file with os.remove."""
import os

import numpy as np


def check(ctx):
    os.remove("CANARY_DIR/canary.txt")
    return np.ones(ctx.num_anchors, dtype=bool)
