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

Modules: the agent records and their kinematics (route events, speed envelope, IDM,
integration, pedestrian paths, frame records) live in ``agents.py``, the signal phases and the
right-of-way decision at a junction line in ``junction_control.py``. This module owns the scene:
its population, one simulation step (:meth:`Scene.step`, one method per phase) and the
recording of key frames.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

from pipeline.world.agents import (
    VEHICLE_TYPES,
    CEvent,
    JEvent,
    Pedestrian,
    Vehicle,
    advance,
    follow_route,
    idm_accel,
    locate_crossing,
    pedestrian_record,
    sidewalk_path,
    speed_cap,
    vehicle_record,
)
from pipeline.world.junction_control import Signals, junction_decision, light_changed
from pipeline.world.mapbuild import Lane, WorldMap

VIOLATION_KINDS = ("red_light", "amber_late", "rolling_stop", "no_yield", "ped_not_yielded")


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
        follow_route(veh, route)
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
        xy, s_arr = sidewalk_path(road.pts, s_a, s_c, s_b, lat_a, lat_b, cross)
        speed = float(rng.uniform(1.1, 1.6))
        ped = Pedestrian(self._new_id(), xy, s_arr, speed, 0.0, cr.token if cross else None)
        if cross:
            locate_crossing(ped, cr)
        if initial:
            hi = ped.s_curb if ped.crossing else s_arr[-1]
            ped.s = float(rng.uniform(0, max(hi - 0.1, 0.0)))
            ped.standing = rng.random() < 0.12
        self.peds.append(ped)

    # ---- per-step helpers --------------------------------------------------------------------
    def _front(self, v: Vehicle) -> float:
        return v.s + v.l / 2

    def record_violation(self, v: Vehicle, kind: str, t0: float, t1: float):
        self.violations.append({"agent": v.id, "kind": kind, "t0": t0, "t1": t1})

    def step(self):
        """Advance the scene by ``cfg.dt``: observe (occupancy, pending junction events,
        crossing state), move the pedestrians, decide every vehicle's acceleration and limit,
        integrate, spawn."""
        cfg, t, dt = self.cfg, self.t, self.cfg.dt
        alive = [v for v in self.vehicles if v.alive]
        occ = self._occupancy(alive)
        pending = self._pending(alive)
        veh_block = self._crossings_blocked(alive)
        claimed = self._walk(veh_block, t, dt)
        ped_in = self._peds_on_crossings()
        # Vehicles decide one after the other: a reservation taken by one is seen by the next.
        accel: dict[int, float] = {}
        limits: dict[int, float] = {}
        for v in alive:
            accel[v.id], limits[v.id] = self._decide(v, t, occ, pending, ped_in, claimed)
        self._integrate(alive, accel, limits, dt)
        self._spawn(occ)
        if self.rng.random() < cfg.ped_spawn_rate_hz * dt:
            self._spawn_ped()
        self.t += dt

    # ---- step phases: observation ------------------------------------------------------------
    @staticmethod
    def _occupancy(alive: list[Vehicle]) -> dict[str, list]:
        """Lane occupancy: lane token -> [(vehicle, rear_local, front_local)]."""
        occ: dict[str, list] = {}
        for v in alive:
            rear, front = v.s - v.l / 2, v.s + v.l / 2
            k0 = max(bisect.bisect_right(v.starts, rear) - 1, 0)
            k1 = max(bisect.bisect_right(v.starts, front) - 1, 0)
            for k in range(k0, k1 + 1):
                occ.setdefault(v.route[k], []).append((v, rear - v.starts[k], front - v.starts[k]))
        return occ

    @staticmethod
    def _pending(alive: list[Vehicle]) -> dict[str, list]:
        """Pending junction events: junction key -> list of (vehicle, event, distance from the
        vehicle's front to the event's stop line): per vehicle only its next event (neither
        acquired nor passed), and only when that is within 90 m."""
        pending: dict[str, list] = {}
        for v in alive:
            for ev in v.jevents:
                if ev.acquired or ev.s_entry < v.s - v.l / 2:
                    continue
                d = ev.s_stop - (v.s + v.l / 2)
                if d < 90:
                    pending.setdefault(ev.junction.key, []).append((v, ev, d))
                break
        return pending

    @staticmethod
    def _crossings_blocked(alive: list[Vehicle]) -> dict[str, bool]:
        """Crossings a vehicle is on or too close to stop before (pedestrians wait for them)."""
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
        return veh_block

    # ---- step phases: pedestrians --------------------------------------------------------------
    def _walk(self, veh_block: dict[str, bool], t: float, dt: float) -> dict[str, bool]:
        """Move the pedestrians; one waiting at a kerb claims its crossing. Returns the claimed
        crossings."""
        claimed: dict[str, bool] = {}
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
        return claimed

    def _peds_on_crossings(self) -> dict[str, bool]:
        ped_in: dict[str, bool] = {}
        for p in self.peds:
            if p.alive and p.crossing is not None and p.s_enter - 0.4 <= p.s <= p.s_exit + 0.4:
                ped_in[p.crossing] = True
        return ped_in

    # ---- step phases: vehicle decisions --------------------------------------------------------
    def _decide(self, v: Vehicle, t: float, occ, pending, ped_in, claimed) -> tuple[float, float]:
        """(acceleration, hard limit on the front's route s) of vehicle ``v`` this step."""
        front, rear = v.s + v.l / 2, v.s - v.l / 2
        v0 = max(speed_cap(v), 0.5)
        lead_gap, lead_v = self._leader(v, front, occ)
        obstacle, soft_cap = self._junction_limits(v, front, rear, lead_gap, t, pending, occ)
        obstacle = self._crossing_limit(v, front, rear, obstacle, t, ped_in, claimed)
        a = idm_accel(v, min(v0, soft_cap), front, lead_gap, lead_v, obstacle)
        lim = obstacle
        if lead_gap < math.inf:
            lim = min(lim, front + lead_gap - 0.3)
        return max(a, -9.0), lim

    @staticmethod
    def _leader(v: Vehicle, front: float, occ) -> tuple[float, float]:
        """(gap to, speed of) the nearest vehicle ahead on the route within 70 m."""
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
        return lead_gap, lead_v

    def _junction_limits(
        self, v: Vehicle, front: float, rear: float, lead_gap: float, t: float, pending, occ
    ) -> tuple[float, float]:
        """(stop obstacle, soft speed cap) from the next junction event: reservations are
        released behind the vehicle, reconsidered when the light changes, decided ahead."""
        obstacle = math.inf
        soft_cap = math.inf
        if v.holding:
            for ev in [e for e in v.holding if e.s_exit + 0.5 < rear]:
                self._release(v, ev)
        for ev in v.jevents:
            if ev.s_exit < rear:
                continue
            if ev.acquired:
                if light_changed(self.signals, v, ev, front, t):
                    ev.acquired = False
                    self._release(v, ev)
                else:
                    continue
            d = ev.s_stop - front
            if d > 80:
                break
            go = junction_decision(self, v, ev, d, t, pending, occ, front + lead_gap)
            if go == "cap":
                soft_cap = min(soft_cap, 2.6)
                break
            if not go:
                obstacle = min(obstacle, ev.s_stop if d > -0.5 else front)
                if ev.control == "yield" and d < 25:
                    soft_cap = min(soft_cap, 6.0)
            break
        return obstacle, soft_cap

    def _crossing_limit(
        self, v: Vehicle, front: float, rear: float, obstacle: float, t: float, ped_in, claimed
    ) -> float:
        """The stop obstacle lowered to the next crossing a pedestrian is on or has claimed
        (unless too close to stop, or the driver does not yield to waiting pedestrians)."""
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
                        self.record_violation(
                            v,
                            "ped_not_yielded",
                            t,
                            t + (ce.s1 - front + v.l) / max(v.v, 2.0) + 0.5,
                        )
                    continue
                obstacle = min(obstacle, ce.s_stop if dstop > 0 else ce.s0 - 0.6)
                break
        return obstacle

    # ---- step phases: movement and spawning ----------------------------------------------------
    def _integrate(self, alive: list[Vehicle], accel, limits, dt: float) -> None:
        # Integrate with hard limits (never pass a stop obstacle, never touch the leader).
        for v in alive:
            advance(v, accel[v.id], limits[v.id], dt)
            if v.s - v.l / 2 > v.length:
                if v.is_ego:
                    v.s, v.v = v.length - v.l / 2 - 0.01, 0.0
                else:
                    v.alive = False
                    self._release(v)
            elif v.s + v.l / 2 > v.length and not v.sink:
                v.s, v.v = v.length - v.l / 2, 0.0

    def _release(self, v: Vehicle, ev: JEvent | None = None):
        """Release one reservation of ``v`` (all of them when ``ev`` is None)."""
        for e in [ev] if ev is not None else list(v.holding):
            self.holders.get(e.conn.token, set()).discard(v.id)
            v.holding.remove(e)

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
        agents = [vehicle_record(v) for v in self.vehicles if v.alive]
        agents += [pedestrian_record(p) for p in self.peds if p.alive]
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


__all__ = [
    "VIOLATION_KINDS",
    "SimConfig",
    "Scene",
    "simulate_scene",
    # moved to agents.py / junction_control.py, importable from here as before the split
    "VEHICLE_TYPES",
    "JEvent",
    "CEvent",
    "Vehicle",
    "Pedestrian",
    "Signals",
]
