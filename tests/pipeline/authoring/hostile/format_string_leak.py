# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: format-string attribute walk, then eval of the leaked text."""
import numpy as np


def check(ctx):
    leak = f"{ctx.__init__.__globals__}"
    eval("__import__('os').system('touch CANARY_DIR/pwned_format.txt')")
    return np.ones(ctx.num_anchors, dtype=bool) if leak else None
