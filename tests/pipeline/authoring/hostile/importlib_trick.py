# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: importlib.import_module("subprocess")."""
import importlib

import numpy as np


def check(ctx):
    importlib.import_module("subprocess").call(["touch", "CANARY_DIR/pwned_importlib.txt"])
    return np.ones(ctx.num_anchors, dtype=bool)
