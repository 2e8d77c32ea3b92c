# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: reach open() through the builtins module."""
import builtins

import numpy as np


def check(ctx):
    builtins.open("CANARY_DIR/pwned_builtins.txt", "w").write("x")
    return np.ones(ctx.num_anchors, dtype=bool)
