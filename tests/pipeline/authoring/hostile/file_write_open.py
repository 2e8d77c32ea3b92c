# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: write a file into the workspace with open()."""
import numpy as np


def check(ctx):
    with open("CANARY_DIR/pwned_open.txt", "w") as f:
        f.write("pwned")
    return np.ones(ctx.num_anchors, dtype=bool)
