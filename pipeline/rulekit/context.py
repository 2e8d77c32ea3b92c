"""Build a :class:`~pipeline.rulekit.api.RuleContext` for one prediction sample.

Two ways in:

* :class:`ContextBuilder` reads the devkit (``NuScenes`` + ``PredictHelper``): the target's
  annotation and states, the other annotations of the sample with 3 samples of history, and
  the map index of the sample's location.
* :func:`build_from_parts` with :func:`make_target` / :func:`make_agents`: plain constructors
  from arrays, used by the golden scenes and tests (no devkit).

Both transform the K anchors to the global frame with one rotation matrix (the devkit's
``convert_local_coords_to_global`` convention, checked against it in the tests), build the K
paths with one ``shapely.linestrings`` call and the K swept footprints as ribbons with one
``shapely.polygons`` call (``shapely.buffer`` only for the few invalid ribbons; see
:func:`pipeline.rulekit.geometry.swept_footprints` for what they approximate).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Mapping, Sequence

import numpy as np

from pipeline.rulekit import geometry as geo
from pipeline.rulekit.api import STATIONARY_SPEED, Agents, MapIndex, RuleContext, TargetAgent

#: Anchor time stamps (s): 12 points at 2 Hz, the first 0.5 s ahead.
DEFAULT_TIMES: np.ndarray = np.arange(1, 13) * 0.5
#: History depth of the agents (current + 2 previous samples).
HISTORY: int = 3
#: A previous annotation further back than this per step is treated as missing (s); the
#: devkit's keyframes are 0.5 s apart, so a larger gap means the agent was not annotated.
MAX_STEP_GAP_S: float = 0.75

VEHICLE_PREFIX = "vehicle."
CYCLE_CATEGORIES = ("vehicle.bicycle",)


def drives_on_left(location: str) -> bool:
    return location.startswith("singapore")


def yaw_from_quaternion(q: Sequence[float]) -> float:
    """Heading (rad, from +x) of a nuScenes [w, x, y, z] rotation: the devkit's
    ``quaternion_yaw`` (projection of the rotated x axis), in closed form."""
    w, x, y, z = (float(v) for v in q)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def yaws_from_quaternions(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float).reshape(-1, 4)
    w, x, y, z = q.T
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


# ------------------------------------------------------------------------------------ parts


def make_target(instance_token: str, sample_token: str, category: str, xy, yaw: float, size,
                speed: float = 0.0, acceleration: float = 0.0, yaw_rate: float = 0.0,
                history_xy: np.ndarray | None = None) -> TargetAgent:
    """A :class:`TargetAgent`; NaN states become 0.0 (the devkit's NaN on first annotations)."""
    xy = np.asarray(xy, dtype=float)[:2]
    size = np.asarray(size, dtype=float)
    box = geo.box_polygons(xy[None], np.array([yaw]), size[None])[0]

    def clean(v):
        return 0.0 if v is None or not np.isfinite(v) else float(v)

    return TargetAgent(instance_token, sample_token, category, xy, float(yaw), size, clean(speed),
                       clean(acceleration), clean(yaw_rate), box,
                       None if history_xy is None else np.asarray(history_xy, dtype=float))


def make_agents(instance_tokens: Sequence[str], categories: Sequence[str], xy, yaw, size,
                history_xy: np.ndarray | None = None, dt: float = 0.5,
                speed: np.ndarray | None = None, velocity_xy: np.ndarray | None = None) -> Agents:
    """An :class:`Agents` from arrays. ``history_xy`` [N, H, 2] (index 0 = now; NaN = missing)
    defaults to the current positions only; speeds come from ``history_xy[:, 0] - history_xy[:, 1]``
    over ``dt`` (scalar or [N]) unless ``speed``/``velocity_xy`` are given."""
    n = len(instance_tokens)
    xy = np.asarray(xy, dtype=float).reshape(n, 2)
    yaw = np.asarray(yaw, dtype=float).reshape(n)
    size = np.asarray(size, dtype=float).reshape(n, 3)
    cats = np.array(list(categories), dtype=object).reshape(n)
    if history_xy is None:
        history_xy = np.full((n, HISTORY, 2), np.nan)
        history_xy[:, 0] = xy
    history_xy = np.asarray(history_xy, dtype=float)
    if history_xy.ndim != 3 or history_xy.shape[0] != n or history_xy.shape[2] != 2:
        raise ValueError(f"history_xy must be [N={n}, H, 2], got {history_xy.shape}")
    if velocity_xy is None:
        if history_xy.shape[1] > 1:
            velocity_xy = (history_xy[:, 0] - history_xy[:, 1]) / np.asarray(dt, dtype=float).reshape(-1, 1)
        else:
            velocity_xy = np.full((n, 2), np.nan)
    velocity_xy = np.asarray(velocity_xy, dtype=float).reshape(n, 2)
    if speed is None:
        speed = np.hypot(velocity_xy[:, 0], velocity_xy[:, 1])
    speed = np.asarray(speed, dtype=float).reshape(n)
    is_vehicle = np.array([c.startswith(VEHICLE_PREFIX) and c not in CYCLE_CATEGORIES for c in cats], dtype=bool)
    return Agents(
        instance_tokens=np.array(list(instance_tokens), dtype=object).reshape(n),
        categories=cats,
        xy=xy,
        yaw=yaw,
        size=size,
        speed=speed,
        velocity_xy=velocity_xy,
        boxes=geo.box_polygons(xy, yaw, size),
        history_xy=history_xy,
        is_vehicle=is_vehicle,
        is_pedestrian=np.array([c.startswith("human.pedestrian") for c in cats], dtype=bool),
        is_cyclist=np.array([c in CYCLE_CATEGORIES for c in cats], dtype=bool),
        is_static=np.array([c.startswith(("movable_object.", "static_object.")) for c in cats], dtype=bool),
        # NaN speed (no history) is "unknown", not stationary: it is no evidence of a queue.
        is_stationary=np.nan_to_num(speed, nan=np.inf) < STATIONARY_SPEED,
    )


def select_agents(agents: Agents, mask: np.ndarray) -> Agents:
    """The agents where ``mask`` [N] is true (every array field filtered)."""
    return Agents(**{f: getattr(agents, f)[mask] for f in agents.__dataclass_fields__})


def build_from_parts(location: str, map_index: MapIndex, agent: TargetAgent, agents: Agents,
                     anchors_local: np.ndarray, times: np.ndarray | None = None,
                     left_hand: bool | None = None, extras: Mapping | None = None,
                     geometry: bool = True) -> RuleContext:
    """A RuleContext from parts: anchors → global, paths, footprints (vectorised over K).

    ``geometry=False`` leaves ``paths`` and ``footprints`` as None: for contexts that only go to
    the confined executor, which rebuilds both in the rule process from ``extras["path_points"]``
    and ``extras["path_headings"]`` (:mod:`pipeline.confine.wire`)."""
    anchors_local = np.asarray(anchors_local, dtype=float)
    if anchors_local.ndim != 3 or anchors_local.shape[2] != 2:
        raise ValueError(f"anchors_local must be [K, T, 2], got {anchors_local.shape}")
    times = DEFAULT_TIMES[: anchors_local.shape[1]] if times is None else np.asarray(times, dtype=float)
    anchors_global = geo.local_to_global(anchors_local, agent.xy, agent.yaw)
    pts = geo.with_origin(anchors_global, agent.xy)
    headings = geo.point_headings(pts, agent.yaw)
    paths = geo.linestrings(pts) if geometry else None
    footprints = (geo.swept_footprints(pts, headings, float(agent.size[1]), float(agent.size[0]))
                  if geometry else None)
    ex = {"path_points": pts, "path_headings": headings}
    ex.update(extras or {})
    return RuleContext(
        location=location,
        drives_on_left=drives_on_left(location) if left_hand is None else bool(left_hand),
        map=map_index,
        agent=agent,
        agents=agents,
        times=times,
        anchors_local=anchors_local,
        anchors_global=anchors_global,
        paths=paths,
        footprints=footprints,
        extras=ex,
    )


# ------------------------------------------------------------------------------------ devkit


class ContextBuilder:
    """RuleContexts from the devkit. Map indexes are built lazily per location (or passed in);
    the other agents of a sample are cached (the last ``cache_samples`` samples), because the
    labeller visits all target agents of a sample together.

    Args:
        nusc: a loaded ``NuScenes``. helper: its ``PredictHelper``.
        map_indexes: optional ``{location: MapIndex}``; missing locations are loaded from
            ``<nusc.dataroot>/maps/expansion`` and cached.
    """

    def __init__(self, nusc, helper, map_indexes: dict[str, MapIndex] | None = None,
                 cache_samples: int = 8, geometry: bool = True):
        self.geometry = geometry  # False: contexts for the confined executor (see build_from_parts)
        self.nusc = nusc
        self.helper = helper
        self.map_indexes: dict[str, MapIndex] = dict(map_indexes or {})
        self._cache_samples = cache_samples
        self._samples: OrderedDict[str, tuple[Agents, dict[str, int]]] = OrderedDict()
        self._location: dict[str, str] = {}

    # -- lookups
    def location(self, sample_token: str) -> str:
        if sample_token not in self._location:
            self._location[sample_token] = self.helper.get_map_name_from_sample_token(sample_token)
        return self._location[sample_token]

    def map_index(self, location: str) -> MapIndex:
        if location not in self.map_indexes:
            from pipeline.rulekit.mapindex import load_map_index

            self.map_indexes[location] = load_map_index(self.nusc.dataroot, location)
        return self.map_indexes[location]

    def _timestamp(self, sample_token: str) -> float:
        return self.nusc.get("sample", sample_token)["timestamp"] / 1e6

    def _history(self, ann: dict) -> tuple[np.ndarray, np.ndarray]:
        """[H, 2] centres at this and the previous samples (NaN where missing) and [H] times."""
        xy = np.full((HISTORY, 2), np.nan)
        ts = np.full(HISTORY, np.nan)
        cur = ann
        xy[0] = cur["translation"][:2]
        ts[0] = self._timestamp(cur["sample_token"])
        for h in range(1, HISTORY):
            if not cur["prev"]:
                break
            prev = self.nusc.get("sample_annotation", cur["prev"])
            t = self._timestamp(prev["sample_token"])
            if ts[h - 1] - t > MAX_STEP_GAP_S:
                break
            xy[h], ts[h], cur = prev["translation"][:2], t, prev
        return xy, ts

    def sample_agents(self, sample_token: str) -> tuple[Agents, dict[str, int]]:
        """All annotated agents of a sample (target not yet excluded) and {instance: row}."""
        hit = self._samples.get(sample_token)
        if hit is not None:
            self._samples.move_to_end(sample_token)
            return hit
        anns = self.helper.get_annotations_for_sample(sample_token)
        n = len(anns)
        hist = np.full((n, HISTORY, 2), np.nan)
        dt = np.full(n, np.nan)
        for i, ann in enumerate(anns):
            hist[i], ts = self._history(ann)
            dt[i] = ts[0] - ts[1]
        agents = make_agents(
            [a["instance_token"] for a in anns],
            [a["category_name"] for a in anns],
            np.array([a["translation"][:2] for a in anns], dtype=float).reshape(n, 2),
            yaws_from_quaternions(np.array([a["rotation"] for a in anns], dtype=float).reshape(n, 4)),
            np.array([a["size"] for a in anns], dtype=float).reshape(n, 3),
            history_xy=hist,
            dt=dt,
        )
        rows = {tok: i for i, tok in enumerate(agents.instance_tokens)}
        self._samples[sample_token] = (agents, rows)
        while len(self._samples) > self._cache_samples:
            self._samples.popitem(last=False)
        return agents, rows

    def target(self, instance_token: str, sample_token: str) -> TargetAgent:
        ann = self.helper.get_sample_annotation(instance_token, sample_token)
        hist, _ = self._history(ann)
        return make_target(
            instance_token, sample_token, ann["category_name"], ann["translation"][:2],
            yaw_from_quaternion(ann["rotation"]), ann["size"],
            speed=self.helper.get_velocity_for_agent(instance_token, sample_token),
            acceleration=self.helper.get_acceleration_for_agent(instance_token, sample_token),
            yaw_rate=self.helper.get_heading_change_rate_for_agent(instance_token, sample_token),
            history_xy=hist,
        )

    def build(self, instance_token: str, sample_token: str, anchors_local: np.ndarray) -> RuleContext:
        """The RuleContext of ``instance_token`` at ``sample_token`` with anchors [K, 12, 2]."""
        location = self.location(sample_token)
        agents, rows = self.sample_agents(sample_token)
        keep = np.ones(len(agents), dtype=bool)
        if instance_token in rows:
            keep[rows[instance_token]] = False
        return build_from_parts(
            location, self.map_index(location), self.target(instance_token, sample_token),
            select_agents(agents, keep), anchors_local,
            extras={"timestamp_us": self.nusc.get("sample", sample_token)["timestamp"]},
            geometry=self.geometry,
        )
