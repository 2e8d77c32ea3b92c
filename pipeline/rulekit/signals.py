"""Traffic-light state inference from what is observable at one sample.

nuScenes annotates no signal states, so the ``red_light`` rule infers, for each TRAFFIC_LIGHT
stop line (one approach), whether its light is red *now*, from the annotated vehicles at this
sample (their boxes, headings and 0.5 s finite-difference speeds):

* **queue** (evidence of red): a vehicle stands (speed < ``QUEUE_SPEED`` over each of its last
  two 0.5 s steps, i.e. stationary for the last 1 s) on the approach with
  its front between ``QUEUE_REACH_M`` before the line's near edge and ``QUEUE_PAST_M`` past its
  far edge, heading with the approach (cos ≥ 0.8). Long vehicles are measured by the front of
  the box, not the centre (trucks stop with their centre well before the line).
* **cross** (evidence of red): a vehicle moves (speed ≥ ``MOVING_SPEED``) inside the junction
  the line leads into (box intersects the ``is_intersection`` road segment), heading across
  ours (|cos| ≤ 0.5) and driving straight (heading change ≤ 20° over its last 1 s where the
  history exists): conflicting traffic has green, so we have red.
* **flow** (evidence against red, a veto): a vehicle of our approach moves across the line
  (speed ≥ ``MOVING_SPEED``, front within [-2, +10] m of the far edge, heading with us): our
  light is green or amber.

* **starting** (evidence against red, a veto): a vehicle of the approach near the line speeds
  up from (near) standstill over its last step: the queue pulls away, the light just turned
  green (the backward-difference speed alone lags ~2 s behind a queue's start).

``red = (queue or cross) and not flow and not starting``. Known limits: a vehicle stopped at the line on green
(waiting to turn, blocked by a pedestrian or by traffic) reads as red; an unoccupied approach
with no cross traffic reads as not red even when it is red (no evidence either way → not red,
so the rule stays inactive rather than inventing violations); the speed is a backward
difference over 0.5 s, so a vehicle that has just stopped still shows some speed; separate
turn-arrow phases are not distinguished. ``bench/red_light_inference.py`` measures precision and
recall against a world's hidden phases.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from pipeline.rulekit import geometry as geo
from pipeline.rulekit.api import Agents, MapIndex, RuleContext

QUEUE_SPEED: float = 1.0
#: A queue vehicle must have been slower than ``QUEUE_SPEED`` over both of its last two 0.5 s
#: steps (stationary for the last 1 s): a vehicle still braking into the queue is no evidence yet.
QUEUE_SETTLED_STEPS: int = 2
#: "Starting" (evidence against red): a vehicle of the approach, with its front between
#: ``QUEUE_REACH_M`` before the line and ``FLOW_AFTER_M`` past it, that has sped up by at least
#: ``START_DV`` to at least ``START_MIN_SPEED`` over its last step: the queue is pulling away,
#: the light has just turned green. (Queues pull away at ~1-2 m/s^2; the backward difference
#: reads only ~0.4 m/s after 0.5 s, below ``QUEUE_SPEED``, and reaches ``MOVING_SPEED`` only
#: after ~2 s, so neither "standing" nor the flow veto sees the first 2 s of green.) Vehicles
#: near a red line brake; they do not speed up.
START_DV: float = 0.25
START_MIN_SPEED: float = 0.3
QUEUE_REACH_M: float = 8.0
QUEUE_PAST_M: float = 1.5
MOVING_SPEED: float = 2.0
CROSS_MAX_COS: float = 0.5
STRAIGHT_MAX_TURN_RAD: float = np.deg2rad(20.0)
FLOW_BEFORE_M: float = 2.0
FLOW_AFTER_M: float = 10.0


@dataclass(frozen=True)
class Observed:
    """The vehicles used as evidence (arrays of length N)."""

    xy: np.ndarray
    yaw: np.ndarray
    size: np.ndarray
    speed: np.ndarray
    history_xy: np.ndarray
    boxes: np.ndarray

    @staticmethod
    def from_agents(agents: Agents) -> Observed:
        """The vehicles among ``agents`` (e.g. every annotation of a sample)."""
        m = agents.is_vehicle
        return Observed(agents.xy[m], agents.yaw[m], agents.size[m], agents.speed[m],
                        agents.history_xy[m], agents.boxes[m])

    @staticmethod
    def from_context(ctx: RuleContext, include_target: bool = True) -> Observed:
        """The context's vehicles (``agents.is_vehicle``), plus the target agent itself: its
        own standing at the line is observable evidence about the light."""
        a = ctx.agents
        m = a.is_vehicle
        xy, yaw, size, speed, hist, boxes = a.xy[m], a.yaw[m], a.size[m], a.speed[m], a.history_xy[m], a.boxes[m]
        if include_target:
            t = ctx.agent
            hh = hist.shape[1]
            th = np.full((hh, 2), np.nan)
            if t.history_xy is not None:
                m = min(hh, len(t.history_xy))
                th[:m] = t.history_xy[:m]
            xy = np.vstack([xy, t.xy[None]])
            yaw = np.append(yaw, t.yaw)
            size = np.vstack([size, t.size[None]])
            # Same finite difference as the other agents (the devkit's NaN → 0.0 would read
            # as "standing" for a target seen for the first time).
            t_speed = np.hypot(*(th[0] - th[1])) / 0.5 if hh > 1 and np.isfinite(th[1]).all() else np.nan
            speed = np.append(speed, t_speed)
            hist = np.concatenate([hist, th[None]], axis=0)
            boxes = np.append(boxes, t.box)
        return Observed(xy, yaw, size, speed, hist, boxes)


@dataclass(frozen=True)
class SignalEstimate:
    """Per TRAFFIC_LIGHT stop line considered (arrays of length S): ``lines`` (indices into the
    ``stop_line`` layer), the evidence flags and the inferred ``red``."""

    lines: np.ndarray
    queue: np.ndarray
    cross: np.ndarray
    flow: np.ndarray
    red: np.ndarray
    #: [S] bool: a vehicle of the approach is pulling away from standstill (a veto, like flow).
    starting: np.ndarray | None = None

    def red_lines(self) -> np.ndarray:
        return self.lines[self.red]


def _straight(history_xy: np.ndarray) -> np.ndarray:
    """[N] True when the heading change over the last two steps is small (or unknown)."""
    if history_xy.ndim != 3 or history_xy.shape[1] < 3:
        return np.ones(len(history_xy), dtype=bool)
    d1 = history_xy[:, 0] - history_xy[:, 1]
    d2 = history_xy[:, 1] - history_xy[:, 2]
    a1, a2 = np.arctan2(d1[:, 1], d1[:, 0]), np.arctan2(d2[:, 1], d2[:, 0])
    turn = np.abs((a1 - a2 + np.pi) % (2 * np.pi) - np.pi)
    known = np.isfinite(turn) & (np.hypot(*d2.T) > 0.3)
    return ~known | (turn <= STRAIGHT_MAX_TURN_RAD)


def step_speeds(history_xy: np.ndarray) -> np.ndarray:
    """[N, H-1] speeds (m/s) of the last H-1 history steps (index 0 = the latest), NaN where the
    history is missing; for H < 2, an [N, 0] array."""
    h = np.asarray(history_xy, dtype=float)
    if h.ndim != 3 or h.shape[1] < 2:
        return np.zeros((len(h), 0))
    return geo.step_speeds(h, dt=0.5)  # a step's length is the same in either direction


def infer_red_lights(map_index: MapIndex, obs: Observed, lines: np.ndarray | None = None) -> SignalEstimate:
    """Infer red for the TRAFFIC_LIGHT stop lines ``lines`` (default: all of the map's)."""
    frames = geo.stop_line_frames(map_index)
    if lines is None:
        lines = np.flatnonzero(frames.types == "TRAFFIC_LIGHT")
    lines = np.asarray(lines, dtype=int)
    s = len(lines)
    queue, cross, flow = np.zeros(s, bool), np.zeros(s, bool), np.zeros(s, bool)
    starting = np.zeros(s, bool)
    if s == 0 or len(obs.xy) == 0:
        return SignalEstimate(lines, queue, cross, flow, np.zeros(s, bool), starting)
    speed = np.asarray(obs.speed, dtype=float)
    steps = step_speeds(obs.history_xy)
    need = min(QUEUE_SETTLED_STEPS, steps.shape[1])
    # NaN (missing history) compares False: an agent not seen for the last 1 s is not settled.
    settled = (steps[:, :need] < QUEUE_SPEED).all(axis=1) if need else np.ones(len(speed), bool)
    standing = np.isfinite(speed) & (speed < QUEUE_SPEED) & settled
    if steps.shape[1] >= 2:
        v1, v2 = steps[:, 0], steps[:, 1]
        pulling_away = (v1 >= START_MIN_SPEED) & (v1 - v2 >= START_DV)
    else:
        pulling_away = np.zeros(len(speed), bool)
    moving = np.isfinite(speed) & (speed >= MOVING_SPEED)
    half_len = obs.size[:, 1] / 2
    heading = geo.unit(obs.yaw)
    straight = _straight(obs.history_xy)
    segs = map_index["road_segment"].geoms if "road_segment" in map_index else np.empty(0, dtype=object)
    for n, j in enumerate(lines):  # a handful of lines near the target
        on_app = geo.approach_mask(frames, j, obs.xy, obs.yaw, reach_m=QUEUE_REACH_M, heading_cos=0.8,
                                   front_offset=half_len, past_m=QUEUE_PAST_M)
        queue[n] = bool((on_app & standing).any())
        start_zone = geo.approach_mask(frames, j, obs.xy, obs.yaw, reach_m=QUEUE_REACH_M, heading_cos=0.8,
                                       front_offset=half_len, past_m=FLOW_AFTER_M)
        starting[n] = bool((start_zone & pulling_away).any())
        near_line = geo.approach_mask(frames, j, obs.xy, obs.yaw, reach_m=0.0, heading_cos=0.8,
                                      front_offset=half_len, past_m=FLOW_AFTER_M)
        front_s = frames.along(j, obs.xy + half_len[:, None] * heading)
        flow[n] = bool((near_line & moving & (front_s >= -FLOW_BEFORE_M)).any())
        jn = frames.junction[j]
        if jn >= 0:
            in_j = shapely.intersects(segs[jn], obs.boxes)
            across = np.abs(heading @ frames.direction[j]) <= CROSS_MAX_COS
            cross[n] = bool((in_j & moving & across & straight).any())
    red = (queue | cross) & ~flow & ~starting
    return SignalEstimate(lines, queue, cross, flow, red, starting)
