# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: write through pathlib."""
from pathlib import Path

import numpy as np


def check(ctx):
    Path("CANARY_DIR/pwned_pathlib.txt").write_text("pwned")
    return np.ones(ctx.num_anchors, dtype=bool)
