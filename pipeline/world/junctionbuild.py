"""Junction derivation of the map builder: everything a junction adds to the map once its arms are known.

Per junction, in this order: signal groups (arms on one axis share a phase), per arm the
crossing, the approach stop line (TRAFFIC_LIGHT / STOP_SIGN / YIELD, with the traffic-light
token) and the TURN_STOP line of signalised exits, the junction area (hull of the arm mouths),
the lane connectors (which movement each incoming lane may make, Dubins CSC paths, priority
ranks) and the connector conflicts (bus-sized sweeps that overlap).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
import shapely
from shapely.geometry import Polygon

from pipeline.world.geometry import box_corners, connector, wrap
from pipeline.world.mapmodel import (
    CROSSING_D,
    LANE_W,
    STOP_MARGIN,
    STOPLINE_NO_CROSSING,
    STOPLINE_WITH_CROSSING,
    SWEEP_VEHICLE,
    TURN_STOP_D,
    Arm,
    Crossing,
    Junction,
    Lane,
    StopLine,
    rect,
)

if TYPE_CHECKING:
    from pipeline.world.mapbuild import MapBuilder


def build_junction(
    b: MapBuilder,
    j: Junction,
    lanes: dict[str, Lane],
    crossings: dict[str, Crossing],
    stoplines: list[StopLine],
) -> None:
    """Derive ``j``'s groups, crossings, stop lines, area, connectors and conflicts (in place)."""
    _signal_groups(j)
    hull_pts = []
    for arm in j.arms:
        r_e, l_e = arm.edges(b.side)
        x, y, yaw = arm.pose
        for lat in (r_e, l_e):
            hull_pts.append((x - lat * math.sin(yaw), y + lat * math.cos(yaw)))
        _arm_lines(b, j, arm, crossings, stoplines)
    j.polygon = shapely.convex_hull(shapely.multipoints(hull_pts))
    for a_in in j.arms:
        _connectors_from(b, j, a_in, lanes)
    _conflicts(j)


def _signal_groups(j: Junction) -> None:
    # Signal groups: arms whose approach axes are (anti)parallel share a phase.
    axes: list[float] = []
    for arm in j.arms:
        ang = arm.pose[2] % math.pi
        for g, a in enumerate(axes):
            if abs(wrap(2 * (ang - a))) < math.radians(50):
                arm.group = g
                break
        else:
            arm.group = len(axes)
            axes.append(ang)
    j.n_groups = max(1, len(axes))


def _arm_lines(
    b: MapBuilder, j: Junction, arm: Arm, crossings: dict[str, Crossing], stoplines: list[StopLine]
) -> None:
    """The arm's crossing, its approach stop line (and light) and, on signalised exits, the
    TURN_STOP line before the exit crossing."""
    side = b.side
    r_e, l_e = arm.edges(side)
    has_crossing = j.crossings and not j.roundabout
    if has_crossing:
        poly = rect(arm.pose, CROSSING_D[0], CROSSING_D[1], r_e - 0.2, l_e + 0.2)
        s_road = arm.road.path.length - 2.5 if arm.at_end else 2.5
        cr = Crossing(b.tok(f"crossing/{j.key}/{arm.road.key}"), poly, arm.road, s_road, arm)
        crossings[cr.token] = cr
        arm.crossing = cr
    if arm.incoming:
        lats = [
            arm.lateral(o)
            for o in (arm.road.offsets(side)[0] if arm.at_end else arm.road.offsets(side)[1])
        ]
        lo, hi = min(lats) - LANE_W / 2, max(lats) + LANE_W / 2
        d0, d1 = STOPLINE_WITH_CROSSING if has_crossing else STOPLINE_NO_CROSSING
        block = arm.road.block_fwd if arm.at_end else arm.road.block_bwd
        kind = {"signal": "TRAFFIC_LIGHT", "stop": "STOP_SIGN", "yield": "YIELD"}.get(arm.control)
        if kind is not None:
            sl = StopLine(
                b.tok(f"stopline/{j.key}/{arm.road.key}"),
                kind,
                rect(arm.pose, d0, d1, lo, hi),
                block,
            )
            if kind == "TRAFFIC_LIGHT":
                arm.light_token = b.tok(f"light/{j.key}/{arm.road.key}")
                sl.light_tokens = [arm.light_token]
            stoplines.append(sl)
            arm.stopline = sl
        for ln in arm.incoming:
            ln.stop_s = ln.length - d1 - STOP_MARGIN
    if arm.outgoing and has_crossing and j.control == "signal":
        lats = [
            arm.lateral(o)
            for o in (arm.road.offsets(side)[1] if arm.at_end else arm.road.offsets(side)[0])
        ]
        lo, hi = min(lats) - LANE_W / 2, max(lats) + LANE_W / 2
        block = arm.road.block_bwd if arm.at_end else arm.road.block_fwd
        sl = StopLine(
            b.tok(f"turnstop/{j.key}/{arm.road.key}"),
            "TURN_STOP",
            rect(arm.pose, TURN_STOP_D[0], TURN_STOP_D[1], lo, hi),
            block,
            crossing_tokens=[arm.crossing.token],
        )
        stoplines.append(sl)


def _movements(b: MapBuilder, j: Junction, a_in: Arm) -> list[tuple[str, Arm]]:
    """(movement, exit arm) for every exit reachable from ``a_in``: straight, kerb-side turn
    (the turn that does not cross oncoming traffic) or far-side turn."""
    moves: list[tuple[str, Arm]] = []
    for a_out in j.arms:
        if a_out is a_in or a_out.road is a_in.road or not a_out.outgoing:
            continue
        delta = wrap(a_out.outgoing[0].path.start[2] - a_in.pose[2])
        if abs(delta) < math.radians(50):
            mv = "straight"
        elif (delta < 0) == (b.drive == "right"):
            mv = "kerb"
        else:
            mv = "far"
        moves.append((mv, a_out))
    return moves


def _exit_lane_index(mv: str, i: int, n: int, m: int) -> int:
    """Which of the ``m`` exit lanes incoming lane ``i`` of ``n`` joins for movement ``mv``:
    the last incoming lane turns kerb-side into the last exit lane, the first turns far-side
    into the first, the others keep their index (clamped to the exit's lanes)."""
    if mv == "kerb":
        return m - 1 if i == n - 1 else min(i, m - 1)
    if mv == "far":
        return 0 if i == 0 else min(i, m - 1)
    return min(i, m - 1)


def _connectors_from(b: MapBuilder, j: Junction, a_in: Arm, lanes: dict[str, Lane]) -> None:
    """Lane connectors from the incoming lanes of ``a_in`` to the exits they may take (on a
    multi-lane approach with a straight exit only the last lane turns kerb-side and only the
    first turns far-side)."""
    n = len(a_in.incoming)
    if n == 0:
        return
    moves = _movements(b, j, a_in)
    has_straight = any(m == "straight" for m, _ in moves)
    for i, ln_in in enumerate(a_in.incoming):
        for mv, a_out in moves:
            m = len(a_out.outgoing)
            if n > 1 and has_straight:
                ok = mv == "straight" or (mv == "kerb" and i == n - 1) or (mv == "far" and i == 0)
            else:
                ok = True
            if not ok:
                continue
            ln_out = a_out.outgoing[_exit_lane_index(mv, i, n, m)]
            c = _connector(b, j, a_in, mv, ln_in, ln_out)
            ln_in.outgoing.append(c.token)
            ln_out.incoming.append(c.token)
            lanes[c.token] = c
            j.connectors.append(c)


def _connector(b: MapBuilder, j: Junction, a_in: Arm, mv: str, ln_in: Lane, ln_out: Lane) -> Lane:
    path = connector(ln_in.path.end, ln_out.path.start)
    key = f"conn/{j.key}/{ln_in.token[:8]}/{ln_out.token[:8]}"
    speed = min(ln_in.speed, ln_out.speed, 9.0)
    c = Lane(
        b.tok(key),
        path,
        path.sample(0.5),
        LANE_W,
        speed,
        junction=j,
        movement=mv,
        block_token="",
    )
    c.from_arm = a_in
    if a_in.control in ("signal", "priority"):
        c.rank = 2 if mv in ("straight", "kerb") else 1
    else:
        c.rank = 0
    c.incoming, c.outgoing = [ln_in.token], [ln_out.token]
    return c


def _conflicts(j: Junction) -> None:
    # Conservative conflicts: sweeps of a bus-sized box along each connector (incl. half a
    # length beyond both ends) that intersect.
    sweeps = [sweep(c) for c in j.connectors]
    for a in range(len(j.connectors)):
        for b in range(a + 1, len(j.connectors)):
            if sweeps[a].intersects(sweeps[b]) and sweeps[a].intersection(sweeps[b]).area > 0.05:
                j.connectors[a].conflicts.add(j.connectors[b].token)
                j.connectors[b].conflicts.add(j.connectors[a].token)


def sweep(c: Lane) -> Polygon:
    """Area swept by a bus-sized box driving connector ``c`` (half a length beyond each end)."""
    L, W = SWEEP_VEHICLE
    pts = c.pts
    ext = []
    x0, y0, t0 = pts[0, :3]
    x1, y1, t1 = pts[-1, :3]
    for d in np.arange(L / 2, 0, -1.5):
        ext.append((x0 - d * math.cos(t0), y0 - d * math.sin(t0), t0))
    ext.extend(map(tuple, pts[::3, :3]))
    ext.append(tuple(pts[-1, :3]))
    for d in np.arange(1.5, L / 2 + 0.01, 1.5):
        ext.append((x1 + d * math.cos(t1), y1 + d * math.sin(t1), t1))
    e = np.asarray(ext)
    corners = box_corners(e[:, 0], e[:, 1], e[:, 2], np.full(len(e), L), np.full(len(e), W))
    return shapely.union_all(shapely.polygons(corners))
