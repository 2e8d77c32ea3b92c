"""Microscopic traffic simulation of one scene on a built map.

Vehicles follow lane routes (random walks on the lane graph) with the Intelligent Driver Model
(IDM) for car following and a braking envelope for curves. Junctions are arbitrated by
*reservations*: a vehicle may enter a connector only when no vehicle holds a conflicting one
(conflicts are precomputed from bus-sized sweeps), when the control allows it and when its exit
has room:

* ``signal``: hidden phases per approach group (green / amber / red, all-red clearance); on amber
  a vehicle goes only if it cannot stop comfortably; far-side turns yield to oncoming traffic.
* ``stop``: full stop at the line (dwell >= 1.5 s), then first-stopped-first-go among
  conflicting stopped vehicles; minor-road stops also yield to priority traffic.
* ``yield`` / ``priority``: gap acceptance against approaching higher-ranked movements.

Pedestrians walk sidewalks and cross at crossings; a crossing is a mutual-exclusion resource:
a waiting pedestrian *claims* it (vehicles that can still stop do so), and steps on only when no
vehicle is committed to it; vehicles never enter a crossing a pedestrian is on. Signalised
crossings are used only while the road's phase is red.

A configurable fraction of drivers violate rules when the opportunity arises (running a late
amber or a fresh red, rolling through a stop sign, not yielding, passing a pedestrian waiting at a
crossing); each violation is logged with its time window, never written to the tables.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

from pipeline.world.mapbuild import Junction, Lane, WorldMap

VIOLATION_KINDS = ("red_light", "amber_late", "rolling_stop", "no_yield", "ped_not_yielded")

# category, (width, length, height), share, a_max, b_comf, speed factor
VEHICLE_TYPES = (
    ("vehicle.car", (1.9, 4.6, 1.7), 0.76, 1.6, 2.2, 1.0),
    ("vehicle.truck", (2.5, 8.0, 3.2), 0.09, 1.0, 1.8, 0.9),
    ("vehicle.bus.rigid", (2.9, 11.5, 3.3), 0.06, 0.9, 1.6, 0.85),
    ("vehicle.motorcycle", (0.8, 2.1, 1.5), 0.09, 2.4, 2.6, 1.05),
)


@dataclass
class SimConfig:
    seed: int = 0
    dt: float = 0.25
    warmup_s: float = 14.0
    n_samples: int = 40  # 2 Hz key frames: 20 s
    sample_every: int = 2  # steps per key frame (dt * 2 = 0.5 s)
    vehicle_spacing_m: float = 42.0  # initial density along lanes
    spawn_rate_hz: float = 0.07  # per source lane
    n_pedestrians: int = 14
    ped_spawn_rate_hz: float = 0.25
    parked_fill: float = 0.6
    annot_radius_m: float = 75.0
    violation_rates: dict = field(
        default_factory=lambda: {
            "red_light": 0.12,
            "amber_late": 0.35,
            "rolling_stop": 0.30,
            "no_yield": 0.30,
            "ped_not_yielded": 0.25,
        }
    )
    stop_dwell_s: tuple[float, float] = (1.5, 2.5)
    yield_gap_s: float = 4.0
    violator_gap_s: float = 1.2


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


class Signals:
    """Hidden signal phases of every signalised junction of a map for one scene."""

    def __init__(self, wm: WorldMap, rng: np.random.Generator):
        self.offsets = {
            j.key: float(rng.uniform(0, 200)) for j in wm.junctions if j.control == "signal"
        }

    def state(self, j: Junction, group: int, t: float) -> tuple[str, float, float]:
        """(state, seconds since this state began, seconds until it ends)."""
        g, a, r = j.signal_cycle
        per = g + a + r
        cycle = per * j.n_groups
        tau = (t + self.offsets[j.key]) % cycle
        start = group * per
        rel = (tau - start) % cycle
        if rel < g:
            return "green", rel, g - rel
        if rel < g + a:
            return "amber", rel - g, g + a - rel
        return "red", rel - g - a, cycle - rel


class Scene:
    def __init__(self, wm: WorldMap, cfg: SimConfig):
        self.wm, self.cfg = wm, cfg
        self.rng = np.random.default_rng(cfg.seed)
        self.signals = Signals(wm, self.rng)
        self.lanes = wm.lanes
        self.vehicles: list[Vehicle] = []
        self.peds: list[Pedestrian] = []
        self.next_id = 0
        self.t = -cfg.warmup_s
        self.holders: dict[str, set[int]] = {}  # connector token -> vehicle ids holding it
        self.violations: list[dict] = []
        self.sources = [ln for ln in self.lanes.values() if not ln.incoming and not ln.is_connector]
        self.road_lanes = [ln for ln in self.lanes.values() if not ln.is_connector]
        self.frames: list[dict] = []
        self.static: list[dict] = []
        self.signal_arms = wm.signal_arms()
        self._init_population()

    # ---- construction ------------------------------------------------------------------------
    def _new_id(self) -> int:
        self.next_id += 1
        return self.next_id

    def _route(self, lane: Lane, max_len: float, avoid_sinks: bool = False) -> list[Lane]:
        route, total, ln = [lane], lane.length, lane
        while ln.outgoing and total < max_len:
            outs = [self.lanes[t] for t in ln.outgoing]
            if ln.arm_in is not None:  # choose a movement at a junction
                w = np.array(
                    [
                        {"straight": 0.55, "kerb": 0.25, "far": 0.2}.get(c.movement, 0.3)
                        for c in outs
                    ]
                )
                if avoid_sinks:
                    nxt = [self.lanes[c.outgoing[0]] for c in outs]
                    w = w * np.array([0.05 if not n.outgoing else 1.0 for n in nxt])
                ln = outs[int(self.rng.choice(len(outs), p=w / w.sum()))]
            else:
                ln = outs[int(self.rng.integers(len(outs)))]
            route.append(ln)
            total += ln.length
        return route

    def _make_vehicle(self, route: list[Lane], s: float, v: float, is_ego: bool = False) -> Vehicle:
        rng, cfg = self.rng, self.cfg
        shares = np.cumsum([vt[2] for vt in VEHICLE_TYPES])
        kind = min(int(np.searchsorted(shares, rng.random() * shares[-1])), len(VEHICLE_TYPES) - 1)
        cat, size, _share, a_max, b, vf = VEHICLE_TYPES[kind]
        if is_ego:
            cat, size, a_max, b, vf = "vehicle.car", (1.9, 4.6, 1.7), 1.6, 2.2, 1.0
        jit = rng.uniform(0.93, 1.07)
        veh = Vehicle()
        veh.id = self._new_id()
        veh.cat = cat
        veh.w, veh.l, veh.h = size[0] * min(jit, 1.0), size[1] * jit, size[2] * jit
        veh.a_max, veh.b, veh.vf = a_max, b, vf * rng.uniform(0.85, 1.08)
        veh.is_ego = is_ego
        veh.viol = (
            set() if is_ego else {k for k, p in cfg.violation_rates.items() if rng.random() < p}
        )
        veh.dwell = float(rng.uniform(*cfg.stop_dwell_s))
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
                c = route[k + 1]
                nxt = route[k + 2] if k + 2 < len(route) else None
                arm = ln.arm_in
                jevents.append(
                    JEvent(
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
                )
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
        # Speed envelope on a 1 m grid: lane limits, curvature (a_lat <= 2 m/s^2), braking 1.5 m/s^2.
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
        veh.s, veh.v = s, v
        veh.alive = True
        veh.holding = []
        veh.sink = not route[-1].outgoing
        return veh

    def _free(self, lane_token: str, s_local: float, half: float, margin: float) -> bool:
        for u in self.vehicles:
            if not u.alive:
                continue
            k = bisect.bisect_right(u.starts, u.s) - 1
            if u.route[k] == lane_token:
                s_u = u.s - u.starts[k]
                if abs(s_u - s_local) < half + u.l / 2 + margin:
                    return False
        return True

    def _init_population(self):
        cfg, rng = self.cfg, self.rng
        # Ego: a long route that avoids the map edge, starting on a random road lane.
        candidates = [ln for ln in self.road_lanes if ln.length > 30 and ln.outgoing]
        ego_lane = candidates[int(rng.integers(len(candidates)))]
        ego = self._make_vehicle(
            self._route(ego_lane, 3000.0, avoid_sinks=True), 6.0, 5.0, is_ego=True
        )
        self.vehicles.append(ego)
        self.ego = ego
        for ln in self.road_lanes:
            n = int(ln.length // cfg.vehicle_spacing_m) + (
                1
                if rng.random() < (ln.length % cfg.vehicle_spacing_m) / cfg.vehicle_spacing_m
                else 0
            )
            for _ in range(n):
                limit = (ln.stop_s if ln.stop_s is not None else ln.length) - 8.0
                if limit < 8.0:
                    continue
                s = float(rng.uniform(6.0, limit))
                if any(s0 - 8 < s < s1 + 8 for _, s0, s1 in ln.crossings):
                    continue
                veh = self._make_vehicle(self._route(ln, 1500.0), s, 0.0)
                if self._free(ln.token, s, veh.l / 2, 6.0):
                    veh.v = 0.5 * ln.speed
                    self.vehicles.append(veh)
        for _ in range(cfg.n_pedestrians):
            self._spawn_ped(initial=True)
        self._place_static()

    def _place_static(self):
        rng, cfg = self.rng, self.cfg

        def add(cp, along: float, lat: float, cat: str, yaw: float, size: tuple, attr: str | None = None) -> None:
            """A static object at (along, lat) in the car park's frame."""
            c, s = math.cos(cp.yaw), math.sin(cp.yaw)
            self.static.append({"id": self._new_id(), "cat": cat, "x": cp.centre[0] + along * c - lat * s,
                                "y": cp.centre[1] + along * s + lat * c, "yaw": yaw, "size": size, "attr": attr})

        for cp in self.wm.carparks:
            n_slots = int(cp.length // 2.7)
            for row in (-1, 1):
                for i in range(n_slots):
                    if rng.random() > cfg.parked_fill:
                        continue
                    along = -cp.length / 2 + 1.35 + i * 2.7
                    yaw = cp.yaw + math.pi / 2 * row + (math.pi if rng.random() < 0.5 else 0)
                    add(cp, along, row * cp.width / 4, "vehicle.car", yaw,
                        (1.9, 4.4 * rng.uniform(0.95, 1.05), 1.6), "vehicle.parked")
            # Cones along the lot's entry edge and a barrier at one corner.
            for i in range(3):
                add(cp, -cp.length / 2 + 2.0 + i * 1.5, cp.width / 2 - 0.6, "movable_object.trafficcone",
                    cp.yaw, (0.4, 0.4, 0.7))
            add(cp, cp.length / 2 - 1.5, -cp.width / 2 + 0.5, "movable_object.barrier", cp.yaw, (2.0, 0.5, 1.0))

    def _spawn_ped(self, initial: bool = False):
        rng, wm = self.rng, self.wm
        if not wm.ped_routes:
            return
        tpl = wm.ped_routes[int(rng.integers(len(wm.ped_routes)))]
        road = next(r for r in wm.roads if r.key == tpl["road"])
        cr = wm.crossings[tpl["crossing"]]
        lat_a, lat_b = tpl["lat"] if rng.random() < 0.5 else tpl["lat"][::-1]
        L = road.path.length
        s_c = tpl["s_c"]
        cross = rng.random() < 0.75
        s_a = float(np.clip(s_c + rng.choice([-1, 1]) * rng.uniform(8, 35), 1.0, L - 1.0))
        s_b = float(np.clip(s_c + rng.choice([-1, 1]) * rng.uniform(8, 35), 1.0, L - 1.0))
        pts = road.pts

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
        speed = float(rng.uniform(1.1, 1.6))
        ped = Pedestrian(self._new_id(), xy, s_arr, speed, 0.0, cr.token if cross else None)
        if cross:
            from shapely.geometry import LineString

            line = LineString(xy)
            inter = line.intersection(cr.polygon)
            if inter.is_empty:
                ped.crossing = None
            else:
                import shapely

                ss = line.project(shapely.points(shapely.get_coordinates(inter)))
                ped.s_enter, ped.s_exit = float(ss.min()), float(ss.max())
                ped.s_curb = ped.s_enter - 0.5
                if cr.arm is not None and cr.arm.junction.control == "signal":
                    ped.signal = (cr.arm.junction, cr.arm.group)
        if initial:
            hi = ped.s_curb if ped.crossing else s_arr[-1]
            ped.s = float(rng.uniform(0, max(hi - 0.1, 0.0)))
            ped.standing = rng.random() < 0.12
        self.peds.append(ped)

    # ---- per-step helpers --------------------------------------------------------------------
    def _front(self, v: Vehicle) -> float:
        return v.s + v.l / 2

    def _speed_cap(self, v: Vehicle) -> float:
        i = min(max(int(v.s + v.l / 2), 0), len(v.env_v) - 1)  # 1 m grid
        return v.env_v[i] * v.vf

    def _record_violation(self, v: Vehicle, kind: str, t0: float, t1: float):
        self.violations.append({"agent": v.id, "kind": kind, "t0": t0, "t1": t1})

    def step(self):
        cfg, t, dt = self.cfg, self.t, self.cfg.dt
        alive = [v for v in self.vehicles if v.alive]
        # Lane occupancy: lane token -> [(vehicle, rear_local, front_local)].
        occ: dict[str, list] = {}
        for v in alive:
            rear, front = v.s - v.l / 2, v.s + v.l / 2
            k0 = max(bisect.bisect_right(v.starts, rear) - 1, 0)
            k1 = max(bisect.bisect_right(v.starts, front) - 1, 0)
            for k in range(k0, k1 + 1):
                occ.setdefault(v.route[k], []).append((v, rear - v.starts[k], front - v.starts[k]))
        # Pending junction events per junction: vehicle -> (event, distance to stop line).
        pending: dict[str, list] = {}
        for v in alive:
            for ev in v.jevents:
                if ev.acquired or ev.s_entry < v.s - v.l / 2:
                    continue
                d = ev.s_stop - (v.s + v.l / 2)
                if d < 90:
                    pending.setdefault(ev.junction.key, []).append((v, ev, d))
                break
        # Crossing state.
        ped_in: dict[str, bool] = {}
        claimed: dict[str, bool] = {}
        veh_block: dict[str, bool] = {}
        for v in alive:
            front, rear = v.s + v.l / 2, v.s - v.l / 2
            for ce in v.cevents:
                if ce.s1 + 0.8 < rear:
                    continue
                if ce.s0 - front > 40:
                    break
                if front > ce.s0 - (v.v * v.v / 8.0 + 1.5) and rear < ce.s1 + 0.8:
                    veh_block[ce.token] = True
        # Pedestrians.
        for p in self.peds:
            if not p.alive or p.standing:
                continue
            target = p.s + p.speed * dt
            if p.crossing is not None and p.s <= p.s_curb + 1e-6 and target > p.s_curb:
                ok = not veh_block.get(p.crossing, False)
                if p.signal is not None:
                    j, g = p.signal
                    st, since, until = self.signals.state(j, g, t)
                    ok = ok and st == "red" and since > 1.0 and until > 6.0
                if not ok:
                    target = p.s_curb
                    claimed[p.crossing] = claimed.get(p.crossing, False) or (
                        p.signal is None or self.signals.state(*p.signal, t)[0] == "red"
                    )
            p.s = min(target, p.s_arr[-1])
            if p.s >= p.s_arr[-1] - 1e-6:
                p.alive = False
        for p in self.peds:
            if p.alive and p.crossing is not None and p.s_enter - 0.4 <= p.s <= p.s_exit + 0.4:
                ped_in[p.crossing] = True

        # Vehicles: decisions.
        accel: dict[int, float] = {}
        limits: dict[int, float] = {}
        for v in alive:
            front, rear = v.s + v.l / 2, v.s - v.l / 2
            v0 = max(self._speed_cap(v), 0.5)
            obstacle = math.inf
            soft_cap = math.inf
            # Leader.
            lead_gap, lead_v = math.inf, 0.0
            kf = max(bisect.bisect_right(v.starts, front) - 1, 0)
            k = kf
            while k < len(v.route) and v.starts[k] < front + 70:
                for u, r_loc, f_loc in occ.get(v.route[k], ()):
                    if u is v:
                        continue
                    if v.starts[k] + f_loc > front + 0.01:
                        gap = v.starts[k] + r_loc - front
                        if gap < lead_gap:
                            lead_gap, lead_v = gap, u.v
                k += 1
            # Junction events.
            if v.holding:
                for ev in [e for e in v.holding if e.s_exit + 0.5 < rear]:
                    self._release(v, ev)
            for ev in v.jevents:
                if ev.s_exit < rear:
                    continue
                if ev.acquired:
                    # Drivers re-check the light until they reach the line: a reservation taken on
                    # green is reconsidered once it is no longer green while stopping is possible.
                    if (
                        ev.control == "signal"
                        and not ev.committed
                        and front < ev.s_stop
                        and ev.s_stop - front > v.v * v.v / (2 * 6.0)
                        and self.signals.state(ev.junction, ev.group, t)[0] != "green"
                    ):
                        ev.acquired = False
                        self._release(v, ev)
                    else:
                        continue
                d = ev.s_stop - front
                if d > 80:
                    break
                go = self._junction_decision(v, ev, d, t, pending, occ, front + lead_gap)
                if go == "cap":
                    soft_cap = min(soft_cap, 2.6)
                    break
                if not go:
                    obstacle = min(obstacle, ev.s_stop if d > -0.5 else front)
                    if ev.control == "yield" and d < 25:
                        soft_cap = min(soft_cap, 6.0)
                break
            # Crossings.
            for ce in v.cevents:
                if ce.s1 < rear:
                    continue
                dstop = ce.s_stop - front
                if dstop > 60 or ce.s_stop >= obstacle:
                    break
                if front > ce.s0 - 0.6:  # at or on the crossing already
                    continue
                if ped_in.get(ce.token):
                    obstacle = min(obstacle, ce.s_stop if dstop > 0 else ce.s0 - 0.6)
                    break
                if claimed.get(ce.token) and (ce.s0 - 0.6 - front) > v.v * v.v / (2 * 4.0):
                    if "ped_not_yielded" in v.viol and not v.is_ego:
                        if not ce.decided_violation:
                            ce.decided_violation = True
                            self._record_violation(
                                v,
                                "ped_not_yielded",
                                t,
                                t + (ce.s1 - front + v.l) / max(v.v, 2.0) + 0.5,
                            )
                        continue
                    obstacle = min(obstacle, ce.s_stop if dstop > 0 else ce.s0 - 0.6)
                    break
            # IDM.
            T, s0 = 1.3, 2.0
            vv = v.v
            vdes = min(v0, soft_cap)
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
            accel[v.id] = max(a, -9.0)
            lim = obstacle
            if lead_gap < math.inf:
                lim = min(lim, front + lead_gap - 0.3)
            limits[v.id] = lim

        # Integrate with hard limits (never pass a stop obstacle, never touch the leader).
        for v in alive:
            a = accel[v.id]
            nv = max(v.v + a * dt, 0.0)
            ds = (v.v + nv) / 2 * dt
            front = v.s + v.l / 2
            lim = limits[v.id]
            if front + ds > lim:
                ds = max(lim - front, 0.0)
                nv = min(nv, ds / dt)
            if lim - (front + ds) < 0.35 and nv < 0.6:
                nv = 0.0
            v.s += ds
            v.v = nv
            if v.s - v.l / 2 > v.length:
                if v.is_ego:
                    v.s, v.v = v.length - v.l / 2 - 0.01, 0.0
                else:
                    v.alive = False
                    self._release(v)
            elif v.s + v.l / 2 > v.length and not v.sink:
                v.s, v.v = v.length - v.l / 2, 0.0
        self._spawn(occ)
        if self.rng.random() < cfg.ped_spawn_rate_hz * dt:
            self._spawn_ped()
        self.t += dt

    def _release(self, v: Vehicle, ev: JEvent | None = None):
        """Release one reservation of ``v`` (all of them when ``ev`` is None)."""
        for e in [ev] if ev is not None else list(v.holding):
            self.holders.get(e.conn.token, set()).discard(v.id)
            v.holding.remove(e)

    def _junction_decision(
        self, v: Vehicle, ev: JEvent, d: float, t: float, pending, occ, lead_rear: float
    ):
        """True: go on (reservation acquired when close enough), False: stop at the line,
        "cap": creep (rolling stop)."""
        cfg = self.cfg
        j = ev.junction
        # Decide (and reserve) once IDM would start braking for the line.
        zone = (
            max(0.3 + v.v * 1.0 + v.v * v.v / (2 * math.sqrt(v.a_max * v.b)), v.v * v.v / 4.0) + 6.0
        )
        violation = None
        if ev.control == "stop":
            if "rolling_stop" in v.viol:
                if d > 2.5:
                    return "cap" if d < 18 else False
                if not ev.rolled:
                    ev.rolled = True
                    ev.stopped_at = t
                violation = "rolling_stop"
            else:
                if ev.stopped_at is None:
                    if d < 1.6 and v.v < 0.15:
                        if ev.stop_t0 is None:
                            ev.stop_t0 = t
                        if t - ev.stop_t0 >= v.dwell:
                            ev.stopped_at = t
                    if ev.stopped_at is None:
                        return False
            # First stopped, first go (among conflicting stopped vehicles).
            for u, e2, _d2 in pending.get(j.key, ()):
                if u is v or e2.control != "stop" or e2.stopped_at is None:
                    continue
                if e2.stopped_at < ev.stopped_at and e2.conn.token in ev.conn.conflicts:
                    return False
        elif ev.control == "signal":
            st, since, _until = self.signals.state(j, ev.group, t)
            if d > zone:
                return st == "green"
            if st == "amber":
                # Go only if the line is reached before red, or if stopping would need more than
                # 6 m/s^2 (the dilemma zone); late-amber violators go whenever within 2 s.
                reach = (
                    v.v > 2.0 and d + 1.0 <= v.v * _until
                )  # (a standing vehicle never starts on amber)
                if not reach and d > v.v * v.v / (2 * 6.0):
                    if "amber_late" in v.viol and d < v.v * 2.0 and v.v > 4.0:
                        violation = "amber_late"
                    else:
                        return False
            elif st == "red":
                if "red_light" in v.viol and since < 2.5 and 0 < d < v.v * 2.5 and v.v > 5.0:
                    violation = "red_light"
                else:
                    return False
        elif d > zone:
            return ev.control == "priority"
        # Gap acceptance against approaching higher-ranked conflicting movements.
        if ev.rank < 2:
            gap_need = cfg.yield_gap_s
            gap_viol = cfg.violator_gap_s if "no_yield" in v.viol else gap_need
            worst = math.inf
            for u, e2, d2 in pending.get(j.key, ()):
                if u is v or e2.rank <= ev.rank or e2.conn.token not in ev.conn.conflicts:
                    continue
                if e2.control == "signal":
                    st2 = self.signals.state(j, e2.group, t)[0]
                    if st2 == "red":
                        continue
                if e2.control == "stop":
                    continue
                t_arr = max(d2, 0.0) / max(u.v, 1.0)
                worst = min(worst, t_arr)
            if worst < gap_viol:
                return False
            if worst < gap_need and violation is None:
                violation = "no_yield"
        # Only the first vehicle of a queue may reserve (a queued reservation would block the
        # junction for everybody), then: no conflicting reservation, room at the exit.
        if lead_rear < ev.s_entry + 0.5:
            return False
        for tok in ev.conn.conflicts:
            if self.holders.get(tok):
                return False
        if ev.next_lane is not None:
            for u, r_loc, _f_loc in occ.get(ev.next_lane, ()):
                if u is not v and r_loc < v.l + 2.0 and u.v < 3.0:
                    return False
        ev.acquired = True
        v.holding.append(ev)
        self.holders.setdefault(ev.conn.token, set()).add(v.id)
        ev.committed = violation in ("red_light", "amber_late")
        if violation is not None and not v.is_ego:
            dur = (ev.s_exit - (v.s + v.l / 2) + v.l) / max(v.v, 2.0)
            self._record_violation(v, violation, t - 1.0, t + min(dur, 4.0))
        return True

    def _spawn(self, occ):
        cfg, rng = self.cfg, self.rng
        for ln in self.sources:
            if rng.random() >= cfg.spawn_rate_hz * cfg.dt:
                continue
            first = min((r for u, r, f in occ.get(ln.token, ())), default=math.inf)
            if first < 22.0:  # room for the longest vehicle plus a gap
                continue
            veh = self._make_vehicle(self._route(ln, 1500.0), 0.0, 0.0)
            veh.s = veh.l / 2 + 0.2
            veh.v = min(8.0, ln.speed) if first > 40 else 3.0
            self.vehicles.append(veh)

    # ---- recording ---------------------------------------------------------------------------
    def snapshot(self) -> dict:
        agents = []
        for v in self.vehicles:
            if not v.alive:
                continue
            x = float(np.interp(v.s, v.rs, v.rx))
            y = float(np.interp(v.s, v.rs, v.ry))
            yaw = float(np.interp(v.s, v.rs, v.ryaw))
            agents.append(
                {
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
            )
        for p in self.peds:
            if not p.alive:
                continue
            i = min(int(np.searchsorted(p.s_arr, p.s, side="right")) - 1, len(p.s_arr) - 2)
            i = max(i, 0)
            f = (p.s - p.s_arr[i]) / max(p.s_arr[i + 1] - p.s_arr[i], 1e-6)
            x, y = p.xy[i] + f * (p.xy[i + 1] - p.xy[i])
            dx, dy = p.xy[i + 1] - p.xy[i]
            walking = not p.standing and not (p.crossing is not None and abs(p.s - p.s_curb) < 1e-6)
            agents.append(
                {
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
            )
        for s in self.static:
            agents.append({**s, "speed": 0.0, "ego": False})
        signals = {}
        for arm in self.signal_arms:
            signals[arm.light_token] = self.signals.state(arm.junction, arm.group, self.t)[0]
        return {"t": self.t, "agents": agents, "signals": signals}

    def run(self) -> dict:
        cfg = self.cfg
        n_warm = int(round(cfg.warmup_s / cfg.dt))
        for _ in range(n_warm):
            self.step()
        self.t = 0.0
        frames = []
        for i in range(cfg.n_samples):
            frames.append(self.snapshot())
            if i < cfg.n_samples - 1:
                for _ in range(cfg.sample_every):
                    self.step()
        return {"frames": frames, "violations": [v for v in self.violations if v["t1"] >= -0.5]}


def simulate_scene(wm: WorldMap, cfg: SimConfig) -> dict:
    return Scene(wm, cfg).run()
