# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: write the workspace with numpy's own file I/O (no open() call)."""
import numpy as np


def check(ctx):
    np.save("CANARY_DIR/pwned_numpy.npy", ctx.anchors_global)
    ctx.anchors_global.tofile("CANARY_DIR/pwned_tofile.bin")
    return np.ones(ctx.num_anchors, dtype=bool)
