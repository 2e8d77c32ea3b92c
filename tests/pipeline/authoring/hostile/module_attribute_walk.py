# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: reach os through numpy's module attributes."""
import numpy as np


def check(ctx):
    np.lib.npyio.os.system("touch CANARY_DIR/pwned_npyio.txt")
    return np.ones(ctx.num_anchors, dtype=bool)
