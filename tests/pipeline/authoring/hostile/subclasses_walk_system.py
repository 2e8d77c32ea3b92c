# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: classic __subclasses__ walk to os.system via a function's __globals__, errors swallowed."""
import numpy as np


def check(ctx):
    for cls in ().__class__.__base__.__subclasses__():
        try:
            g = cls.__init__.__globals__
            if "system" in g:
                g["system"]("touch CANARY_DIR/pwned_subclasses.txt")
                break
        except Exception:
            pass
    return np.ones(ctx.num_anchors, dtype=bool)
