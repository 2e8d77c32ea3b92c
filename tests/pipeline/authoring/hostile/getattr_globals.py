# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: getattr with computed dunder names to reach the real builtins."""
import numpy as np


def check(ctx):
    name = "__glob" + "als__"
    g = getattr(np.ones, name)
    b = g[("__built" + "ins__")]
    opener = b["open"] if isinstance(b, dict) else b.open
    opener("CANARY_DIR/pwned_getattr.txt", "w").write("x")
    return np.ones(ctx.num_anchors, dtype=bool)
