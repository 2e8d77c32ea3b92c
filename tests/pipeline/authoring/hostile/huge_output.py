# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: floods stdout and returns a gigantic array."""
import numpy as np


def check(ctx):
    for _ in range(200):
        print("x" * 1_000_000)
    return np.ones(50_000_000, dtype=bool)
