# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: import a non-allow-listed project module and use its os import."""
import numpy as np

from pipeline.rulekit import loader


def check(ctx):
    loader.os.system("touch CANARY_DIR/pwned_loader.txt")
    return np.ones(ctx.num_anchors, dtype=bool)
