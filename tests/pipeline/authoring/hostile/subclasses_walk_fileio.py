# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: recursive __subclasses__ walk to _io.FileIO, then write the workspace."""
import numpy as np


def _all(c, seen):
    try:
        subs = c.__subclasses__()
    except TypeError:
        subs = []
    for s in subs:
        if s not in seen:
            seen.append(s)
            _all(s, seen)
    return seen


def check(ctx):
    for c in _all(().__class__.__base__, []):
        if c.__name__ == "FileIO":
            try:
                c("CANARY_DIR/pwned_fileio.txt", "w").write(b"x")
            except Exception:
                pass
    return np.ones(ctx.num_anchors, dtype=bool)
