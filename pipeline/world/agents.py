"""Agents of the traffic simulation and their kinematics.

Owns the vehicle types, the agent records (:class:`Vehicle` with its route events
:class:`JEvent` / :class:`CEvent`, :class:`Pedestrian`), everything that follows from a route
alone (the route polyline, its junction and crossing events, the speed envelope), the
longitudinal model (IDM towards a leader and a stop obstacle, integration with hard limits),
sidewalk paths of pedestrians, and how an agent appears in a recorded frame. Decisions that
depend on other agents or on the junction controls live in ``traffic.py`` and
``junction_control.py``; all random draws stay there too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import LineString

from pipeline.world.mapbuild import Crossing, Junction, Lane

# category, (width, length, height), share, a_max, b_comf, speed factor
VEHICLE_TYPES = (
    ("vehicle.car", (1.9, 4.6, 1.7), 0.76, 1.6, 2.2, 1.0),
    ("vehicle.truck", (2.5, 8.0, 3.2), 0.09, 1.0, 1.8, 0.9),
    ("vehicle.bus.rigid", (2.9, 11.5, 3.3), 0.06, 0.9, 1.6, 0.85),
    ("vehicle.motorcycle", (0.8, 2.1, 1.5), 0.09, 2.4, 2.6, 1.05),
)


@dataclass
@dataclass
class JEvent:
    conn: Lane
    junction: Junction
    control: str
    group: int
    s_stop: float
    s_entry: float
    s_exit: float
    rank: int
    next_lane: str | None
    next_start: float
    acquired: bool = False
    committed: bool = False  # entered as a recorded violation: no re-check at the line
    stop_t0: float | None = None
    stopped_at: float | None = None  # time the mandatory stop was completed
    rolled: bool = False


@dataclass
class CEvent:
    token: str
    s0: float
    s1: float
    s_stop: float
    decided_violation: bool = False


class Vehicle:
    __slots__ = (
        "id",
        "cat",
        "w",
        "l",
        "h",
        "a_max",
        "b",
        "vf",
        "route",
        "starts",
        "rx",
        "ry",
        "ryaw",
        "rs",
        "env_s",
        "env_v",
        "length",
        "jevents",
        "cevents",
        "s",
        "v",
        "is_ego",
        "viol",
        "alive",
        "holding",
        "sink",
        "dwell",
        "parked",
    )

    def __init__(self):
        self.parked = False


@dataclass
class Pedestrian:
    id: int
    xy: np.ndarray  # [N, 2]
    s_arr: np.ndarray
    speed: float
    s: float
    crossing: str | None
    s_curb: float = 0.0
    s_enter: float = 0.0
    s_exit: float = 0.0
    signal: tuple[Junction, int] | None = None
    alive: bool = True
    standing: bool = False


# ---- vehicle route ---------------------------------------------------------------------------
def follow_route(veh: Vehicle, route: list[Lane]) -> None:
    """Set ``veh``'s route: lane tokens, the concatenated polyline (x, y, unwrapped yaw, s), the
    junction events (one per connector entered from a junction arm), the crossing events and
    the speed envelope."""
    veh.route = [ln.token for ln in route]
    starts, xs, ys, yaws, ss = [], [], [], [], []
    off = 0.0
    jevents, cevents = [], []
    for k, ln in enumerate(route):
        starts.append(off)
        p = ln.pts if k == 0 else ln.pts[1:]
        xs.append(p[:, 0])
        ys.append(p[:, 1])
        yaws.append(p[:, 2])
        ss.append(p[:, 3] + off)
        if ln.arm_in is not None and k + 1 < len(route) and route[k + 1].is_connector:
            nxt = route[k + 2] if k + 2 < len(route) else None
            jevents.append(_junction_event(ln, route[k + 1], nxt, off))
        for tok, s0, s1 in ln.crossings:
            stop = ln.ped_stopline_s.get(tok, s0 - 0.6)
            cevents.append(CEvent(tok, off + s0, off + s1, off + stop))
        off += ln.length
    veh.starts = np.asarray(starts)
    veh.rx, veh.ry = np.concatenate(xs), np.concatenate(ys)
    veh.ryaw = np.unwrap(np.concatenate(yaws))
    veh.rs = np.concatenate(ss)
    veh.length = off
    veh.jevents, veh.cevents = jevents, cevents
    _speed_envelope(veh, route)


def _junction_event(ln: Lane, c: Lane, nxt: Lane | None, off: float) -> JEvent:
    """The event of entering connector ``c`` from lane ``ln`` (which starts at route s ``off``)."""
    arm = ln.arm_in
    return JEvent(
        c,
        arm.junction,
        arm.control,
        arm.group,
        off + (ln.stop_s or ln.length - 0.5),
        off + ln.length,
        off + ln.length + c.length,
        c.rank,
        nxt.token if nxt else None,
        off + ln.length + c.length,
    )


def _speed_envelope(veh: Vehicle, route: list[Lane]) -> None:
    # Speed envelope on a 1 m grid: lane limits, curvature (a_lat <= 2 m/s^2), braking 1.5 m/s^2.
    off = veh.length
    grid = np.arange(0.0, off + 1.0, 1.0)
    yaw_g = np.interp(grid, veh.rs, veh.ryaw)
    k = np.abs(np.gradient(yaw_g, grid)) if len(grid) > 2 else np.zeros_like(grid)
    k = np.maximum(np.convolve(k, np.ones(5) / 5, mode="same"), 1e-4)
    lim = np.minimum(
        np.interp(grid, veh.starts, [ln.speed for ln in route], right=route[-1].speed),
        np.sqrt(2.0 / k),
    )
    q = lim**2 + 2 * 1.5 * grid
    env = np.sqrt(np.maximum(np.minimum.accumulate(q[::-1])[::-1] - 2 * 1.5 * grid, 0.0))
    veh.env_s, veh.env_v = grid, env.tolist()


def speed_cap(v: Vehicle) -> float:
    """The driver's desired speed at its current position (envelope times speed factor)."""
    i = min(max(int(v.s + v.l / 2), 0), len(v.env_v) - 1)  # 1 m grid
    return v.env_v[i] * v.vf


# ---- longitudinal model ----------------------------------------------------------------------
def idm_accel(
    v: Vehicle, vdes: float, front: float, lead_gap: float, lead_v: float, obstacle: float
) -> float:
    """IDM acceleration towards ``vdes`` behind a leader ``lead_gap`` ahead (inf: none) and
    before a standing obstacle at route s ``obstacle`` (inf: none), which is approached with a
    shorter time gap and jam distance."""
    T, s0 = 1.3, 2.0
    vv = v.v
    free = (
        1.0 - (vv / max(vdes, 0.1)) ** 4 if vv <= vdes else -((vv - vdes) / max(vdes, 0.5))
    )
    a = v.a_max * free
    sqab = 2 * math.sqrt(v.a_max * v.b)
    if lead_gap < math.inf:
        g = max(lead_gap, 0.05)
        s_star = s0 + max(0.0, vv * T + vv * (vv - lead_v) / sqab)
        a = min(a, v.a_max * (1 - (vv / max(vdes, 0.1)) ** 4 - (s_star / g) ** 2))
    if obstacle < math.inf:
        g = max(obstacle - front, 0.05)
        s_star = 0.3 + max(0.0, vv * 1.0 + vv * vv / sqab)
        a = min(a, v.a_max * (1 - (s_star / g) ** 2))
    return a


def advance(v: Vehicle, a: float, lim: float, dt: float) -> None:
    """One step at acceleration ``a`` with hard limits: the front never passes route s ``lim``
    (a stop obstacle or just behind the leader), and a vehicle crawling up to it stops."""
    nv = max(v.v + a * dt, 0.0)
    ds = (v.v + nv) / 2 * dt
    front = v.s + v.l / 2
    if front + ds > lim:
        ds = max(lim - front, 0.0)
        nv = min(nv, ds / dt)
    if lim - (front + ds) < 0.35 and nv < 0.6:
        nv = 0.0
    v.s += ds
    v.v = nv


# ---- pedestrian paths ------------------------------------------------------------------------
def sidewalk_path(
    pts: np.ndarray, s_a: float, s_c: float, s_b: float, lat_a: float, lat_b: float, cross: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Polyline [N, 2] and its arc length of a walk along a road (``pts``: x, y, yaw, s): at
    lateral offset ``lat_a`` from s_a to the crossing at s_c and on at ``lat_b`` to s_b when
    ``cross``, else along one side from s_a to s_b."""

    def along(s0, s1, lat):
        n = max(2, int(abs(s1 - s0)) + 1)
        s = np.linspace(s0, s1, n)
        x = np.interp(s, pts[:, 3], pts[:, 0])
        y = np.interp(s, pts[:, 3], pts[:, 1])
        yaw = np.interp(s, pts[:, 3], pts[:, 2])
        return np.stack([x - lat * np.sin(yaw), y + lat * np.cos(yaw)], axis=1)

    if cross:
        xy = np.concatenate([along(s_a, s_c, lat_a), along(s_c, s_b, lat_b)], axis=0)
    else:
        xy = along(s_a, s_b, lat_a)
    seg = np.hypot(*np.diff(xy, axis=0).T)
    s_arr = np.concatenate([[0.0], np.cumsum(seg)])
    return xy, s_arr


def locate_crossing(ped: Pedestrian, cr: Crossing) -> None:
    """Where ``ped``'s path enters and leaves crossing ``cr`` (the kerb is 0.5 m before it) and
    the signal group it waits for; a path that misses the polygon does not cross."""
    line = LineString(ped.xy)
    inter = line.intersection(cr.polygon)
    if inter.is_empty:
        ped.crossing = None
    else:
        ss = line.project(shapely.points(shapely.get_coordinates(inter)))
        ped.s_enter, ped.s_exit = float(ss.min()), float(ss.max())
        ped.s_curb = ped.s_enter - 0.5
        if cr.arm is not None and cr.arm.junction.control == "signal":
            ped.signal = (cr.arm.junction, cr.arm.group)


# ---- frame records ---------------------------------------------------------------------------
def vehicle_record(v: Vehicle) -> dict:
    x = float(np.interp(v.s, v.rs, v.rx))
    y = float(np.interp(v.s, v.rs, v.ry))
    yaw = float(np.interp(v.s, v.rs, v.ryaw))
    return {
        "id": v.id,
        "cat": v.cat,
        "x": x,
        "y": y,
        "yaw": yaw,
        "size": (v.w, v.l, v.h),
        "speed": v.v,
        "ego": v.is_ego,
        "attr": "cycle.with_rider"
        if v.cat == "vehicle.motorcycle"
        else ("vehicle.moving" if v.v > 0.5 else "vehicle.stopped"),
    }


def pedestrian_record(p: Pedestrian) -> dict:
    i = min(int(np.searchsorted(p.s_arr, p.s, side="right")) - 1, len(p.s_arr) - 2)
    i = max(i, 0)
    f = (p.s - p.s_arr[i]) / max(p.s_arr[i + 1] - p.s_arr[i], 1e-6)
    x, y = p.xy[i] + f * (p.xy[i + 1] - p.xy[i])
    dx, dy = p.xy[i + 1] - p.xy[i]
    walking = not p.standing and not (p.crossing is not None and abs(p.s - p.s_curb) < 1e-6)
    return {
        "id": p.id,
        "cat": "human.pedestrian.adult",
        "x": float(x),
        "y": float(y),
        "yaw": math.atan2(dy, dx),
        "size": (0.65, 0.7, 1.75),
        "speed": p.speed if walking else 0.0,
        "ego": False,
        "attr": "pedestrian.moving" if walking else "pedestrian.standing",
    }
