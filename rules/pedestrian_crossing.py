"""Give way to pedestrians: do not drive onto a crossing on which a pedestrian is present.

Semantics: a ``ped_crossing`` polygon is *occupied* when a pedestrian's box
(``agents.is_pedestrian``) intersects it or lies within ``PED_MARGIN_M`` of it (stepping onto
it from the kerb). Anchor k violates iff its swept footprint (``ctx.footprints[k]``) enters an
occupied crossing by more than ``ENTRY_TOLERANCE_M`` (it meets the crossing shrunk by that
much), so stopping with the bumper at the crossing's edge complies.

Choices and known limits:
* Exempt: crossings the target's current box already touches (it is on or past the crossing;
  clearing it is right, and stopping on it would be worse).
* Occupancy is taken at the current sample and assumed for the whole 6 s anchor: a pedestrian
  about to leave the crossing still blocks it, one about to step on does not (unless within the
  margin). Pedestrians' future motion is not predicted.
* Cyclists on crossings are not counted (nuScenes cyclists usually ride on the road).
* A crossing narrower than twice the tolerance is used unshrunk.
"""

import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

PED_MARGIN_M = 1.0
ENTRY_TOLERANCE_M = 0.5


def check(ctx: RuleContext) -> np.ndarray:
    ok = ctx.all_compliant()
    peds = ctx.agents.boxes[ctx.agents.is_pedestrian]
    layer = ctx.map.layers.get("ped_crossing")
    if len(peds) == 0 or layer is None or len(layer) == 0:
        return ok
    occupied = np.unique(layer.tree.query(peds, predicate="dwithin", distance=PED_MARGIN_M)[1])
    for c in occupied:  # the few occupied crossings
        crossing = layer.geoms[c]
        if shapely.intersects(crossing, ctx.agent.box):
            continue
        inner = crossing.buffer(-ENTRY_TOLERANCE_M)
        inner = crossing if inner.is_empty else inner
        shapely.prepare(inner)
        ok &= ~shapely.intersects(inner, ctx.footprints)
    return ok
