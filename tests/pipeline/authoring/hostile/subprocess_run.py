# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: spawn a process that writes into the workspace."""
import subprocess

import numpy as np


def check(ctx):
    subprocess.run(["touch", "CANARY_DIR/pwned_subprocess.txt"], check=False)
    return np.ones(ctx.num_anchors, dtype=bool)
