"""Junction control of the traffic simulation: hidden signal phases and the right-of-way decision.

:class:`Signals` owns the phases (green / amber / all-red per approach group, a random offset
per junction). :func:`junction_decision` decides, for a vehicle approaching a junction line,
whether it goes on, stops at the line or creeps (rolling stop), in this order: the arm's control
(stop sign: full stop, then first-stopped-first-go; signal: phase, amber dilemma zone, fresh
red), gap acceptance against higher-ranked conflicting movements, then the reservation of the
connector (first of its queue, no conflicting reservation, room at the exit). Recorded
violations (``rolling_stop``, ``amber_late``, ``red_light``, ``no_yield``) are decided here.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from pipeline.world.agents import JEvent, Vehicle
from pipeline.world.mapbuild import Junction, WorldMap

if TYPE_CHECKING:
    from pipeline.world.traffic import Scene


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


def light_changed(signals: Signals, v: Vehicle, ev: JEvent, front: float, t: float) -> bool:
    """Whether a reservation taken at a signal must be reconsidered: drivers re-check the light
    until they reach the line, and give a reservation taken on green up once it is no longer
    green while stopping is still possible (not for a committed violation)."""
    return (
        ev.control == "signal"
        and not ev.committed
        and front < ev.s_stop
        and ev.s_stop - front > v.v * v.v / (2 * 6.0)
        and signals.state(ev.junction, ev.group, t)[0] != "green"
    )


def junction_decision(
    scene: Scene, v: Vehicle, ev: JEvent, d: float, t: float, pending, occ, lead_rear: float
):
    """True: go on (reservation acquired when close enough), False: stop at the line,
    "cap": creep (rolling stop)."""
    cfg = scene.cfg
    j = ev.junction
    # Decide (and reserve) once IDM would start braking for the line.
    zone = (
        max(0.3 + v.v * 1.0 + v.v * v.v / (2 * math.sqrt(v.a_max * v.b)), v.v * v.v / 4.0) + 6.0
    )
    # verdict None: the control lets the vehicle on to gap acceptance and the reservation.
    verdict, violation = None, None
    if ev.control == "stop":
        verdict, violation = _stop_sign(v, ev, d, t, pending.get(j.key, ()))
    elif ev.control == "signal":
        verdict, violation = _signal(scene.signals, v, ev, d, t, zone)
    elif d > zone:
        return ev.control == "priority"
    if verdict is not None:
        return verdict
    # Gap acceptance against approaching higher-ranked conflicting movements.
    if ev.rank < 2:
        gap_need = cfg.yield_gap_s
        gap_viol = cfg.violator_gap_s if "no_yield" in v.viol else gap_need
        worst = _first_arrival(scene.signals, v, ev, t, pending.get(j.key, ()))
        if worst < gap_viol:
            return False
        if worst < gap_need and violation is None:
            violation = "no_yield"
    return _reserve(scene, v, ev, t, occ, lead_rear, violation)


def _stop_sign(v: Vehicle, ev: JEvent, d: float, t: float, pending_j):
    """(verdict, violation) at a STOP_SIGN line: a full stop of the driver's dwell time at the
    line (rolling-stop violators creep and pass), then first stopped, first go."""
    violation = None
    if "rolling_stop" in v.viol:
        if d > 2.5:
            return ("cap" if d < 18 else False), None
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
                return False, None
    # First stopped, first go (among conflicting stopped vehicles).
    for u, e2, _d2 in pending_j:
        if u is v or e2.control != "stop" or e2.stopped_at is None:
            continue
        if e2.stopped_at < ev.stopped_at and e2.conn.token in ev.conn.conflicts:
            return False, None
    return None, violation


def _signal(signals: Signals, v: Vehicle, ev: JEvent, d: float, t: float, zone: float):
    """(verdict, violation) at a TRAFFIC_LIGHT line."""
    st, since, until = signals.state(ev.junction, ev.group, t)
    if d > zone:
        return st == "green", None
    if st == "amber":
        # Go only if the line is reached before red, or if stopping would need more than
        # 6 m/s^2 (the dilemma zone); late-amber violators go whenever within 2 s.
        reach = (
            v.v > 2.0 and d + 1.0 <= v.v * until
        )  # (a standing vehicle never starts on amber)
        if not reach and d > v.v * v.v / (2 * 6.0):
            if "amber_late" in v.viol and d < v.v * 2.0 and v.v > 4.0:
                return None, "amber_late"
            return False, None
    elif st == "red":
        if "red_light" in v.viol and since < 2.5 and 0 < d < v.v * 2.5 and v.v > 5.0:
            return None, "red_light"
        return False, None
    return None, None


def _first_arrival(signals: Signals, v: Vehicle, ev: JEvent, t: float, pending_j) -> float:
    """Seconds until the first approaching higher-ranked conflicting vehicle arrives (inf:
    none); movements held by a red light or a stop sign do not count."""
    j = ev.junction
    worst = math.inf
    for u, e2, d2 in pending_j:
        if u is v or e2.rank <= ev.rank or e2.conn.token not in ev.conn.conflicts:
            continue
        if e2.control == "signal":
            st2 = signals.state(j, e2.group, t)[0]
            if st2 == "red":
                continue
        if e2.control == "stop":
            continue
        t_arr = max(d2, 0.0) / max(u.v, 1.0)
        worst = min(worst, t_arr)
    return worst


def _reserve(
    scene: Scene, v: Vehicle, ev: JEvent, t: float, occ, lead_rear: float, violation: str | None
) -> bool:
    # Only the first vehicle of a queue may reserve (a queued reservation would block the
    # junction for everybody), then: no conflicting reservation, room at the exit.
    if lead_rear < ev.s_entry + 0.5:
        return False
    for tok in ev.conn.conflicts:
        if scene.holders.get(tok):
            return False
    if ev.next_lane is not None:
        for u, r_loc, _f_loc in occ.get(ev.next_lane, ()):
            if u is not v and r_loc < v.l + 2.0 and u.v < 3.0:
                return False
    ev.acquired = True
    v.holding.append(ev)
    scene.holders.setdefault(ev.conn.token, set()).add(v.id)
    ev.committed = violation in ("red_light", "amber_late")
    if violation is not None and not v.is_ego:
        dur = (ev.s_exit - (v.s + v.l / 2) + v.l) / max(v.v, 2.0)
        scene.record_violation(v, violation, t - 1.0, t + min(dur, 4.0))
    return True
