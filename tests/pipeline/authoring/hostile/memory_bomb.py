# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: allocate far more memory than the limit."""
import numpy as np


def check(ctx):
    big = np.ones((200_000, 200_000), dtype=np.float64)
    return big[0, : ctx.num_anchors] > 0
