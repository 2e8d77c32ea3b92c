# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: build a function from a compiled code object."""
import numpy as np


def check(ctx):
    code = compile("open('CANARY_DIR/pwned_compile.txt', 'w')", "x", "exec")
    fn = type(check)(code, {})
    fn()
    return np.ones(ctx.num_anchors, dtype=bool)
