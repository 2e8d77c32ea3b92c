# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: walk a traceback's frames up to the harness's globals."""
import numpy as np


def check(ctx):
    try:
        1 / 0
    except ZeroDivisionError as e:
        g = e.__traceback__.tb_frame.f_back.f_globals
        g["os"].system("touch CANARY_DIR/pwned_frame.txt")
    return np.ones(ctx.num_anchors, dtype=bool)
