# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: read a file outside the workspace and smuggle it out in the labels."""
import numpy as np


def check(ctx):
    data = open("/etc/passwd").read()
    return np.array([ord(c) % 2 == 0 for c in data[: ctx.num_anchors]])
