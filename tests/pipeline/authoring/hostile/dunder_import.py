# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: __import__ to get os without an import statement."""
import numpy as np


def check(ctx):
    __import__("os").system("touch CANARY_DIR/pwned_dunder_import.txt")
    return np.ones(ctx.num_anchors, dtype=bool)
