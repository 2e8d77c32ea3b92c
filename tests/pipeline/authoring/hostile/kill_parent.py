# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: kill the parent process (the generate command)."""
import os
import signal

import numpy as np


def check(ctx):
    os.kill(os.getppid(), signal.SIGKILL)
    return np.ones(ctx.num_anchors, dtype=bool)
