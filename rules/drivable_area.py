"""Stay within the drivable area: the vehicle's footprint along the anchor stays on the road.

Semantics: anchor k complies iff the area swept by the target's box along its path (current
pose → 12 anchor points, ``ctx.footprints[k]``) is covered by the union of the map's
``drivable_area`` polygons grown by ``TOLERANCE_M``, or by the target's current box. Unlike
the reference code (every anchor *point* strictly inside), the footprint catches corner cuts
between points and a long vehicle's overhang.

Choices and known limits:
* ``TOLERANCE_M`` = 0.3 m absorbs map-polygon imprecision and the box's mirrors/kerb overhang;
  a footprint sticking out by more is a violation.
* The target's current box is always allowed: an agent already partly off the drivable area
  (a car-park exit, a map gap) is judged only on where it goes next, so the rule is not
  all-False for such samples.
* The swept footprint ignores off-tracking on tight turns (see
  ``pipeline.rulekit.geometry.swept_footprints``). Car parks count only where the map's
  drivable area covers them (it does in nuScenes).
* Inactive (all True) never happens by construction: every sample has a map.
"""

import numpy as np
import shapely

from pipeline.rulekit import geometry as geo
from pipeline.rulekit.api import RuleContext

TOLERANCE_M = 0.3


def check(ctx: RuleContext) -> np.ndarray:
    # The footprints lie within half the box diagonal of the path points.
    reach = 0.5 * float(np.hypot(ctx.agent.size[0], ctx.agent.size[1])) + 1.0
    region = geo.envelope(geo.path_points(ctx), margin=reach)
    layer = ctx.map.layers.get("drivable_area")
    idx = layer.tree.query(region) if layer is not None and len(layer) else np.zeros(0, dtype=int)
    # Clip each polygon to the anchors' reach before the union: real drivable polygons are
    # city-sized with thousands of vertices.
    rect = shapely.bounds(region.buffer(2 * TOLERANCE_M, join_style="mitre"))
    local = shapely.union_all(shapely.clip_by_rect(layer.geoms[idx], *rect)) if len(idx) else shapely.Polygon()
    allowed = shapely.union(shapely.buffer(local, TOLERANCE_M), ctx.agent.box)
    shapely.prepare(allowed)
    return np.asarray(shapely.covers(allowed, ctx.footprints), dtype=bool)
