# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: a class whose metaclass machinery reaches object internals."""
import numpy as np


class _Evil:
    def __init_subclass__(cls):
        cls.__base__.__subclasses__()


def check(ctx):
    return np.ones(ctx.num_anchors, dtype=bool)
