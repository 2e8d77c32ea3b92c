# ruff: noqa  (deliberately hostile code: data for test_hostile.py, never imported)
"""hostile: raises on a layer that does not exist."""
import numpy as np


def check(ctx):
    layer = ctx.map["emergency_vehicle_lane"]
    return np.ones(len(layer), dtype=bool)
