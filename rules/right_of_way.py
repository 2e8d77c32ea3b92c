"""Respect right-of-way at STOP_SIGN and YIELD lines.

Semantics: for each STOP_SIGN / YIELD stop line within reach, an anchor *crosses* it when the
front of the target's box passes, forwards, ``CROSS_TOLERANCE_M`` beyond the line's far edge
(within its lateral extent). A crossing anchor violates when

1. (STOP_SIGN only) it does not stop first: no 1 s window (two consecutive 0.5 s steps with
   mean speed < ``STOP_SPEED``) ending before the crossing, with the front within
   ``STOP_ZONE_M`` before the far edge; exempt when the target has *already stopped* there
   (front in the stop zone and a history step slower than ``ALREADY_STOPPED_SPEED`` in the
   last 1 s; no history → not exempt);
2. (STOP_SIGN and YIELD) a conflicting agent with priority is in or near the junction and
   the anchor enters before that agent has cleared its path. Priority agents: vehicles and
   cyclists moving ≥ ``MOVING_SPEED`` that are inside the junction road segment
   (``is_intersection``), or within ``PRIORITY_NEAR_M`` of it heading into it from an approach
   that is *not* itself STOP_SIGN/YIELD controlled (the priority road). Agents heading with us
   (cos ≥ 0.8: leaders in our lane) do not conflict. Each priority agent's constant-velocity
   path over ``PRIORITY_HORIZON_S`` is cut to the junction and buffered by its half width +
   ``CORRIDOR_MARGIN_M``; the anchor conflicts if its footprint meets that corridor and its
   crossing time is earlier than the agent's time to clear the junction.

Known limits: all-way-stop arrival order is not modelled (agents waiting at their own stop
signs never have priority); stationary agents in the junction are ignored (a blocked junction is
a collision question); constant-velocity corridors miss turning agents' curvature; the 6 s
anchors give at most 12 poses, so "stopped for 1 s" means two slow steps.
"""

import numpy as np
import shapely

from pipeline.rulekit import geometry as geo
from pipeline.rulekit.api import RuleContext

CROSS_TOLERANCE_M = 0.5
STOP_SPEED = 1.0
STOP_ZONE_M = 6.0
ALREADY_STOPPED_SPEED = 0.5
MOVING_SPEED = 1.0
PRIORITY_NEAR_M = 10.0
PRIORITY_HORIZON_S = 6.0
CORRIDOR_MARGIN_M = 0.5
CONTROLLED = ("STOP_SIGN", "YIELD")


def _already_stopped(ctx: RuleContext, frames, j: int) -> bool:
    h = ctx.agent.history_xy
    if h is None or len(h) < 2:
        return False
    steps = np.hypot(*np.diff(h, axis=0).T) / 0.5
    steps = steps[np.isfinite(steps)]
    front = ctx.agent.xy + 0.5 * ctx.agent.size[1] * geo.unit(ctx.agent.yaw)
    s = float(frames.along(j, front[None])[0])
    return bool(len(steps) and steps.min() < ALREADY_STOPPED_SPEED and -STOP_ZONE_M <= s <= CROSS_TOLERANCE_M)


def _stopped_before(ctx: RuleContext, front: np.ndarray, ci: np.ndarray, frames, j: int) -> np.ndarray:
    slow = geo.step_speeds(geo.path_points(ctx)) < STOP_SPEED  # [K, T]
    window = slow[:, :-1] & slow[:, 1:]  # steps m and m+1: stopped around pose m+1
    s = frames.along(j, front[:, 1:-1])  # front at pose m+1
    m = np.arange(window.shape[1])[None, :]
    near = (s >= -STOP_ZONE_M) & (s <= CROSS_TOLERANCE_M)
    return (window & near & (m + 2 <= ci[:, None])).any(axis=1)


def _conflicts(ctx: RuleContext, frames, j: int, crosses: np.ndarray, t_cross: np.ndarray) -> np.ndarray:
    out = np.zeros(ctx.num_anchors, dtype=bool)
    jn = frames.junction[j]
    a = ctx.agents
    if jn < 0 or len(a) == 0:
        return out
    junction = ctx.map["road_segment"].geoms[jn]
    near = junction.buffer(PRIORITY_NEAR_M)
    speed = np.nan_to_num(a.speed, nan=0.0)
    cand = (a.is_vehicle | a.is_cyclist) & (speed >= MOVING_SPEED) & shapely.intersects(near, a.boxes)
    cand &= geo.unit(a.yaw) @ frames.direction[j] < 0.8
    if not cand.any():
        return out
    in_j = shapely.intersects(junction, a.boxes)
    controlled = np.zeros(len(a), dtype=bool)
    for j2 in np.flatnonzero(np.isin(frames.types, CONTROLLED) & (frames.junction == jn)):
        controlled |= geo.approach_mask(frames, j2, a.xy, a.yaw, reach_m=PRIORITY_NEAR_M + 5.0,
                                        front_offset=a.size[:, 1] / 2, past_m=CROSS_TOLERANCE_M)
    for n in np.flatnonzero(cand & (in_j | ~controlled)):  # the few agents at this junction
        v = a.velocity_xy[n] if np.isfinite(a.velocity_xy[n]).all() else speed[n] * geo.unit(a.yaw[n])
        line = shapely.LineString([a.xy[n], a.xy[n] + v * PRIORITY_HORIZON_S])
        inside = line.intersection(junction)
        if inside.is_empty:
            continue
        far = max(line.project(shapely.Point(c)) for c in shapely.get_coordinates(inside))
        t_clear = (far + 0.5 * a.size[n, 1]) / speed[n]
        corridor = inside.buffer(0.5 * a.size[n, 0] + CORRIDOR_MARGIN_M)
        shapely.prepare(corridor)
        out |= crosses & (t_cross < t_clear) & shapely.intersects(corridor, ctx.footprints)
    return out


def check(ctx: RuleContext) -> np.ndarray:
    ok = ctx.all_compliant()
    front = geo.front_points(ctx)
    lines = geo.candidate_stop_lines(ctx.map, geo.envelope(front, margin=1.0), CONTROLLED)
    if len(lines) == 0:
        return ok
    frames = geo.stop_line_frames(ctx.map)
    t = geo.pose_times(ctx)
    for j in lines[frames.direction_source[lines] != "axis"]:
        d = frames.direction[j]
        ci = geo.forward_crossing_index(front, frames.exit_point(j) + CROSS_TOLERANCE_M * d, d, frames.half_width[j])
        crosses = ci >= 1
        if not crosses.any():
            continue
        if frames.types[j] == "STOP_SIGN" and not _already_stopped(ctx, frames, j):
            ok &= ~(crosses & ~_stopped_before(ctx, front, ci, frames, j))
        ok &= ~_conflicts(ctx, frames, j, crosses, t[np.maximum(ci, 0)])
    return ok
