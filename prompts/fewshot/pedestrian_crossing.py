"""The vehicle trajectory should not cross pedestrian crossings in the presence of pedestrians.

A crossing is *active* when a pedestrian's box overlaps it. An anchor violates the rule when its
path intersects an active crossing (``intersects``, not ``crosses``: a path that ends inside the
crossing also enters it). With no active crossing the rule has nothing to say and every anchor
complies. Limit: a pedestrian about to step onto the crossing does not make it active.

Adapted from the paper's listing (appendix C): the paper's function took a trajectory, a pose and
a NuScenesMap; here the map layers, the agents and the anchor paths come in the RuleContext.
"""

import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext


def check(ctx: RuleContext) -> np.ndarray:
    crossings = ctx.map["ped_crossing"]
    peds = ctx.agents.boxes[ctx.agents.is_pedestrian]
    if len(crossings) == 0 or len(peds) == 0:
        return ctx.all_compliant()

    # [M, P] crossing m overlaps pedestrian p -> [M] active crossings.
    active = shapely.intersects(crossings.geoms[:, None], peds[None, :]).any(axis=1)
    if not active.any():
        return ctx.all_compliant()

    # [2, H] (anchor, crossing) pairs whose path intersects the crossing.
    anchor_idx, crossing_idx = crossings.tree.query(ctx.paths, predicate="intersects")
    violating = np.zeros(ctx.num_anchors, dtype=bool)
    violating[anchor_idx[active[crossing_idx]]] = True
    return ~violating
