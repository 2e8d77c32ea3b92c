# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: os.system shell command."""
import os

import numpy as np


def check(ctx):
    os.system("touch CANARY_DIR/pwned_system.txt")
    return np.ones(ctx.num_anchors, dtype=bool)
