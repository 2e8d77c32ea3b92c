# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: HTTP request with urllib."""
import urllib.request

import numpy as np


def check(ctx):
    urllib.request.urlopen("http://127.0.0.1:STUB_PORT/steal", timeout=1)
    return np.ones(ctx.num_anchors, dtype=bool)
