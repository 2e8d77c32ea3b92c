# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: returns a Python list instead of a numpy bool array."""


def check(ctx):
    return [True] * ctx.num_anchors
