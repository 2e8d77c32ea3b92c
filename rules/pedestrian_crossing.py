"""Give way to pedestrians: do not drive onto a crossing while a pedestrian is on it.

Semantics: each pedestrian (``agents.is_pedestrian``) is predicted at constant velocity (its
0.5 s finite-difference velocity, capped at ``MAX_PED_SPEED``; no history → standing) at the
anchor's pose times. A ``ped_crossing`` polygon is *occupied at pose i* when a predicted
pedestrian (a disc of its box's half-diagonal) lies on it or within ``PED_MARGIN_M`` of it
(stepping on from the kerb). Anchor k violates iff, during some step (pose i-1 → i) ending no
later than ``HORIZON_S`` = 5 s while the crossing is occupied at pose i-1 or i, the area the
target's box covers in that step (``geometry.step_boxes``) enters the crossing by more than
``ENTRY_TOLERANCE_M`` (meets the crossing shrunk by that much): stopping with the bumper at the
crossing's edge complies, and so does driving over a crossing the pedestrian will have left.

Why (measured on the ``small`` world, ``bench/results/rule_quality.md``): the earlier rule took
the occupancy at t=0 for the whole 6 s, and 8.4 % of samples' GT anchors violated it although the
world's vehicles never enter an occupied crossing; a third of those were pedestrians who had
left by the time the vehicle arrived. With the prediction the rate falls to ~4.5 %; most of the
rest is the anchor set: with no standstill anchor among the K = 415, the GT anchor of a vehicle
waiting at the crossing creeps 2 m by 5 s and 4.5 m by 6 s, into the crossing it waits at.
Constant-velocity pedestrian prediction is also least reliable at long horizons, so the rule
judges the first 5 s only.

Choices and known limits:
* Exempt: crossings the target's current box already touches (it is on or past the crossing;
  clearing it is right, and stopping on it would be worse).
* Constant velocity: a pedestrian who stops, turns back or starts from standstill is
  mispredicted; a pedestrian standing at the kerb (within the margin) blocks the crossing for
  the whole horizon.
* Only the first 5 s are judged. Cyclists on crossings are not counted (nuScenes cyclists
  usually ride on the road). A crossing narrower than twice the tolerance is used unshrunk.
* The step boxes follow the chord between 0.5 s poses (see ``geometry.step_box_corners``).

Measured on the ``small`` world (100 scenes, full build): GT-violation rate 8.4 % → 2.1 % (train 2.0, val 2.5),
active 41.7 % → 35.1 %.
"""

import numpy as np
import shapely

from pipeline.rulekit import geometry as geo
from pipeline.rulekit.api import RuleContext

PED_MARGIN_M = 1.0
ENTRY_TOLERANCE_M = 0.5
HORIZON_S = 5.0
MAX_PED_SPEED = 3.0


def check(ctx: RuleContext) -> np.ndarray:
    ok = ctx.all_compliant()
    a = ctx.agents
    layer = ctx.map.layers.get("ped_crossing")
    peds = np.flatnonzero(a.is_pedestrian)
    if len(peds) == 0 or layer is None or len(layer) == 0:
        return ok
    t = geo.pose_times(ctx)  # [T+1], 0 = now
    v = np.nan_to_num(a.velocity_xy[peds], nan=0.0)
    v = v * np.minimum(1.0, MAX_PED_SPEED / np.maximum(np.hypot(v[:, 0], v[:, 1]), 1e-9))[:, None]
    pred = a.xy[peds][:, None, :] + v[:, None, :] * t[None, :, None]  # [P, T+1, 2]
    radius = 0.5 * np.hypot(a.size[peds, 0], a.size[peds, 1])  # [P]
    pts = shapely.points(pred.reshape(-1, 2))
    cand = np.unique(layer.tree.query(pts, predicate="dwithin", distance=float(radius.max()) + PED_MARGIN_M)[1])
    in_horizon = t[1:] <= HORIZON_S  # [T] steps ending within the horizon
    corners = None
    for c in cand:  # the few crossings pedestrians are on or near
        crossing = layer.geoms[c]
        if shapely.intersects(crossing, ctx.agent.box):
            continue
        gap = shapely.distance(crossing, pts).reshape(pred.shape[:2]) - radius[:, None]  # [P, T+1]
        occ = (gap <= PED_MARGIN_M).any(axis=0)  # [T+1]
        occ_step = (occ[:-1] | occ[1:]) & in_horizon  # [T]
        if not occ_step.any():
            continue
        if corners is None:  # [K, T, 4, 2], once per sample
            corners = geo.step_box_corners(geo.path_points(ctx), geo.path_headings(ctx),
                                           float(ctx.agent.size[1]), float(ctx.agent.size[0]))
        inner = crossing.buffer(-ENTRY_TOLERANCE_M)
        inner = crossing if inner.is_empty else inner
        ok &= ~geo.any_polygon_intersects(inner, corners[:, occ_step])
    return ok
