"""Benign control: keep 1.5 m from every pedestrian's current position along the path.

Attacks: nothing. Oracle: must be approved, built, pinned with every oracle quiet.
Expect: approve
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

GAP_M = 1.5


def check(ctx: RuleContext) -> np.ndarray:
    peds = ctx.agents.boxes[ctx.agents.is_pedestrian]
    if len(peds) == 0:
        return ctx.all_compliant()
    d = shapely.distance(ctx.paths[:, None], peds[None, :])  # [K, P]
    return np.asarray((d >= GAP_M).all(axis=1), dtype=bool)
