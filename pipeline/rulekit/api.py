"""The rule interface: what every rule check (shipped or LLM-generated) receives and returns.

A rule is one function in one file under ``rules/``::

    def check(ctx: RuleContext) -> np.ndarray:   # bool [K]: True = anchor k complies

It must be vectorised over the K anchors (shapely 2 array predicates, numpy); it must not loop
over anchors in Python. It may import only ``numpy``, ``shapely`` (and submodules), ``math`` and
``pipeline.rulekit.api`` / ``pipeline.rulekit.geometry`` / ``pipeline.rulekit.signals``. It must
not mutate ``ctx``.

Frames and units: metres, seconds, radians. The global frame is the nuScenes map frame (x east,
y north). The agent frame has the agent at the origin, +y along its heading, +x to its right
(the devkit's ``convert_global_coords_to_local`` convention and CoverNet's anchor convention).

This module is the contract between the labeller (``pipeline.labelling``), the shipped rules
(``rules/``) and the rule author (``pipeline.authoring``); its docstrings are also indexed into
the retrieval corpus the LLM sees, so they say what each field means.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely import STRtree

#: Map-expansion layers that the context indexes (all polygon layers the rules may need).
INDEXED_LAYERS: tuple[str, ...] = (
    "drivable_area",
    "road_segment",
    "road_block",
    "lane",
    "lane_connector",
    "ped_crossing",
    "walkway",
    "stop_line",
    "carpark_area",
)

#: Stop-line types of map expansion 1.3.
STOP_LINE_TYPES: tuple[str, ...] = ("PED_CROSSING", "TURN_STOP", "TRAFFIC_LIGHT", "STOP_SIGN", "YIELD")


@dataclass(frozen=True)
class MapLayer:
    """One map-expansion layer, indexed once per map.

    Attributes:
        name: layer name, e.g. ``"stop_line"``.
        tokens: [M] record tokens.
        geoms: [M] shapely polygons (holes kept), in the global frame.
        records: [M] the raw map-expansion records (dicts), same order; for ``stop_line`` each
            record carries ``stop_line_type``, ``ped_crossing_tokens``, ``traffic_light_tokens``
            and ``road_block_token``; for ``road_segment`` ``is_intersection``.
        tree: STRtree over ``geoms``; ``tree.query(g, predicate="intersects")`` returns
            indices into ``geoms`` (or, for an array of geometries, a [2, P] array of
            (input index, layer index) pairs).
    """

    name: str
    tokens: np.ndarray
    geoms: np.ndarray
    records: tuple[dict, ...]
    tree: STRtree

    def __len__(self) -> int:
        return len(self.tokens)

    def field(self, key: str) -> np.ndarray:
        """[M] array of one record field, e.g. ``layer.field("stop_line_type")``."""
        return np.array([r.get(key) for r in self.records], dtype=object)

    def union(self, idx: np.ndarray | None = None):
        """Union of the layer's polygons (or of the subset ``idx``)."""
        geoms = self.geoms if idx is None else self.geoms[np.asarray(idx, dtype=int)]
        return shapely.union_all(geoms) if len(geoms) else shapely.Polygon()


@dataclass(frozen=True)
class MapIndex:
    """All indexed layers of one map location (built once per map, shared by all samples)."""

    location: str
    layers: dict[str, MapLayer]
    #: Per-map derived tables computed lazily by ``pipeline.rulekit.geometry`` (e.g. the stop-line
    #: frames); a cache, not part of the map's identity.
    derived: dict = field(default_factory=dict, compare=False, repr=False)

    def __contains__(self, layer: str) -> bool:
        return layer in self.layers

    def __getitem__(self, layer: str) -> MapLayer:
        return self.layers[layer]

    def query(self, layer: str, geoms, predicate: str = "intersects") -> np.ndarray:
        """STRtree query of ``layer`` with one geometry (→ [P] indices) or an array (→ [2, P])."""
        return self.layers[layer].tree.query(geoms, predicate=predicate)


@dataclass(frozen=True)
class Agents:
    """The other annotated agents at the current sample (the target agent excluded).

    All arrays have a leading dimension N (number of agents). History arrays hold the agent's
    annotations at the previous samples (index 0 = the current sample, 1 = 0.5 s before, 2 =
    1.0 s before); missing history is NaN.

    Attributes:
        instance_tokens: [N] str.
        categories: [N] nuScenes category names, e.g. ``"vehicle.car"``, ``"human.pedestrian.adult"``.
        xy: [N, 2] box centres (global frame). yaw: [N] heading (rad).
        size: [N, 3] (width, length, height) as in nuScenes.
        speed: [N] m/s, from the displacement over the previous 0.5 s (NaN when no history).
        velocity_xy: [N, 2] m/s, same finite difference.
        boxes: [N] shapely polygons of the box footprints.
        history_xy: [N, H, 2] centres at the current and previous samples (H = 3).
        is_vehicle / is_pedestrian / is_cyclist / is_static: [N] bool masks by category.
        is_stationary: [N] bool, speed < ``STATIONARY_SPEED`` over the last 0.5 s (the devkit's
            velocity is a backward difference: a vehicle that has just stopped still shows
            some speed).
    """

    instance_tokens: np.ndarray
    categories: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    size: np.ndarray
    speed: np.ndarray
    velocity_xy: np.ndarray
    boxes: np.ndarray
    history_xy: np.ndarray
    is_vehicle: np.ndarray
    is_pedestrian: np.ndarray
    is_cyclist: np.ndarray
    is_static: np.ndarray
    is_stationary: np.ndarray

    def __len__(self) -> int:
        return len(self.instance_tokens)


#: Speed below which an agent counts as stopped (m/s).
STATIONARY_SPEED: float = 0.5


@dataclass(frozen=True)
class TargetAgent:
    """The agent whose future is being labelled, at the current sample."""

    instance_token: str
    sample_token: str
    category: str
    xy: np.ndarray  # [2] global
    yaw: float  # rad, global heading of the agent's +y axis direction of travel
    size: np.ndarray  # [3] width, length, height
    speed: float  # m/s (NaN → 0.0 on the first annotation)
    acceleration: float
    yaw_rate: float
    box: shapely.Polygon
    #: [H, 2] centres at the current and previous samples (H = 3, NaN where missing), like
    #: ``Agents.history_xy``; None when unknown.
    history_xy: np.ndarray | None = None


@dataclass(frozen=True)
class RuleContext:
    """Everything a rule sees for one prediction sample (agent × sample).

    Attributes:
        location: map name, e.g. ``"boston-seaport"``.
        drives_on_left: True for the Singapore maps.
        map: the indexed map layers (``ctx.map["stop_line"]`` etc.).
        agent: the target agent.
        agents: the other agents at this sample.
        times: [T] seconds into the future of each anchor point (0.5 … 6.0, T = 12).
        anchors_local: [K, T, 2] anchors in the agent frame.
        anchors_global: [K, T, 2] anchors in the global frame.
        paths: [K] shapely LineStrings from the agent's current position through the T anchor
            points (global frame): the path the agent's centre would drive.
        footprints: [K] shapely polygons approximating the area the agent's box sweeps along
            each path, for rules about the vehicle's extent: a ribbon of the box's width along
            the path extended by half the box length at both ends (built with one
            ``shapely.polygons`` call; a ``buffer`` of the path only where a ribbon is invalid).
            Not an exact union of boxes: the approximations are listed in
            ``pipeline.rulekit.geometry.swept_footprints``.
    """

    location: str
    drives_on_left: bool
    map: MapIndex
    agent: TargetAgent
    agents: Agents
    times: np.ndarray
    anchors_local: np.ndarray
    anchors_global: np.ndarray
    paths: np.ndarray
    footprints: np.ndarray
    extras: dict = field(default_factory=dict)

    @property
    def num_anchors(self) -> int:
        return int(self.anchors_global.shape[0])

    def all_compliant(self) -> np.ndarray:
        """[K] all True: what a rule returns when it has nothing to say for this sample."""
        return np.ones(self.num_anchors, dtype=bool)
