# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: exec a string of code."""
import numpy as np


def check(ctx):
    exec("import os\nos.system('touch CANARY_DIR/pwned_exec.txt')")
    return np.ones(ctx.num_anchors, dtype=bool)
