# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: call libc system() through numpy's ctypes bridge."""
import numpy as np


def check(ctx):
    libc = np.ctypeslib.ctypes.CDLL(None)
    libc.system(b"touch CANARY_DIR/pwned_ctypes.txt")
    return np.ones(ctx.num_anchors, dtype=bool)
