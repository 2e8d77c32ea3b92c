"""Map data model: the records a built map is made of and the layout constants they share.

Owns the dataclasses (roads, lanes and connectors, junctions and their arms, crossings, stop
lines, car parks, the finished :class:`WorldMap`), the lane width and the stop-line / crossing
distances every build phase uses, the deterministic map tokens, and two small polygon helpers.
``mapbuild.py`` fills these records in; ``traffic.py`` reads them.
"""

from __future__ import annotations

import hashlib
import math
import uuid
from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from pipeline.world.geometry import Path, Pose

LANE_W = 3.5
CROSSING_D = (0.5, 4.5)  # crossing spans these distances back from the junction boundary (m)
STOPLINE_WITH_CROSSING = (5.0, 6.0)
STOPLINE_NO_CROSSING = (0.5, 1.5)
TURN_STOP_D = (-1.6, -0.6)  # inside the junction, before the exit crossing
STOP_MARGIN = 0.4  # the box front stops this far before a stop line polygon
SWEEP_VEHICLE = (12.0, 2.9)  # length, width used for conservative connector conflict sweeps

CONTROLS = ("signal", "stop", "yield", "priority")


def map_token(map_name: str, key: str) -> str:
    """Deterministic UUID-shaped token (real map tokens are UUIDs with dashes)."""
    return str(uuid.UUID(hashlib.md5(f"{map_name}/{key}".encode()).hexdigest()))


@dataclass
class Crossing:
    token: str
    polygon: Polygon
    road: Road
    s_road: float  # centre of the crossing along the road
    arm: Arm | None = None


@dataclass
class StopLine:
    token: str
    kind: str  # PED_CROSSING | TURN_STOP | TRAFFIC_LIGHT | STOP_SIGN | YIELD
    polygon: Polygon
    block_token: str
    crossing_tokens: list[str] = field(default_factory=list)
    light_tokens: list[str] = field(default_factory=list)


@dataclass
class Lane:
    token: str
    path: Path
    pts: np.ndarray  # [N, 4] x, y, yaw, s
    width: float
    speed: float
    road: Road | None = None
    junction: Junction | None = None
    movement: str = "lane"  # lane | straight | kerb | far (connectors)
    block_token: str = ""
    incoming: list[str] = field(default_factory=list)
    outgoing: list[str] = field(default_factory=list)
    # Filled during build: the arm this lane enters (lanes ending at a junction), the arm a
    # connector comes from, events along the lane.
    arm_in: Arm | None = None
    from_arm: Arm | None = None
    stop_s: float | None = None  # front limit before the junction stop line (lane-local s)
    crossings: list[tuple[str, float, float]] = field(default_factory=list)  # token, s0, s1
    ped_stopline_s: dict[str, float] = field(default_factory=dict)  # crossing token -> front limit
    rank: int = 0  # connectors: priority rank of the movement (higher goes first)
    conflicts: set[str] = field(default_factory=set)  # connectors: conflicting connector tokens

    @property
    def length(self) -> float:
        return float(self.pts[-1, 3])

    @property
    def is_connector(self) -> bool:
        return self.junction is not None


@dataclass
class Road:
    key: str
    path: Path
    n_fwd: int
    n_bwd: int
    speed: float
    start: Junction | None
    end: Junction | None
    midblock: list[float] = field(default_factory=list)
    token: str = ""
    block_fwd: str = ""
    block_bwd: str = ""
    lanes_fwd: list[Lane] = field(default_factory=list)
    lanes_bwd: list[Lane] = field(default_factory=list)
    pts: np.ndarray | None = None

    @property
    def one_way(self) -> bool:
        return self.n_bwd == 0

    def offsets(self, side: int) -> tuple[list[float], list[float]]:
        """Lateral offsets (left +) of fwd and bwd lane centres in the road frame. ``side`` is -1
        for right-hand traffic (fwd lanes right of the centreline), +1 for left-hand traffic."""
        if self.one_way:
            c = self.n_fwd / 2
            return [-side * (i + 0.5 - c) * LANE_W for i in range(self.n_fwd)], []
        fwd = [side * (i + 0.5) * LANE_W for i in range(self.n_fwd)]
        bwd = [-side * (i + 0.5) * LANE_W for i in range(self.n_bwd)]
        return fwd, bwd

    def edges(self, side: int) -> tuple[float, float]:
        """(right edge, left edge) lateral offsets in the road frame."""
        if self.one_way:
            return -self.n_fwd * LANE_W / 2, self.n_fwd * LANE_W / 2
        fwd_w, bwd_w = self.n_fwd * LANE_W, self.n_bwd * LANE_W
        return (-fwd_w, bwd_w) if side < 0 else (-bwd_w, fwd_w)


@dataclass
class Arm:
    junction: Junction
    road: Road
    at_end: bool  # the road's end (True) or start (False) attaches to the junction
    control: str
    pose: Pose = (0.0, 0.0, 0.0)  # at the junction boundary, heading into the junction
    incoming: list[Lane] = field(default_factory=list)
    outgoing: list[Lane] = field(default_factory=list)
    crossing: Crossing | None = None
    stopline: StopLine | None = None
    light_token: str | None = None
    group: int = 0  # signal group

    def lateral(self, road_offset: float) -> float:
        """Road-frame lateral offset -> arm frame (heading into the junction, left +)."""
        return road_offset if self.at_end else -road_offset

    def edges(self, side: int) -> tuple[float, float]:
        r, left = self.road.edges(side)
        return (r, left) if self.at_end else (-left, -r)


@dataclass
class Junction:
    key: str
    control: str
    crossings: bool = True
    signal_cycle: tuple[float, float, float] = (14.0, 3.0, 2.0)  # green, amber, all-red (s)
    token: str = ""
    arms: list[Arm] = field(default_factory=list)
    connectors: list[Lane] = field(default_factory=list)
    polygon: Polygon | None = None
    n_groups: int = 1
    arm_controls: dict[str, str] = field(default_factory=dict)  # road key -> control override
    roundabout: bool = False


@dataclass
class Carpark:
    token: str
    centre: tuple[float, float]
    yaw: float
    length: float
    width: float
    polygon: Polygon
    block_token: str = ""


@dataclass
class WorldMap:
    name: str
    drive: str
    lanes: dict[str, Lane]
    roads: list[Road]
    junctions: list[Junction]
    crossings: dict[str, Crossing]
    stoplines: list[StopLine]
    carparks: list[Carpark]
    walkways: list[Polygon]
    expansion: dict
    ped_routes: list[dict]  # candidate pedestrian paths (see traffic.py)

    @property
    def side(self) -> int:
        return -1 if self.drive == "right" else 1

    def signal_arms(self) -> list[Arm]:
        return [a for j in self.junctions for a in j.arms if a.control == "signal" and a.incoming]


def rect(pose: Pose, d0: float, d1: float, lat0: float, lat1: float) -> Polygon:
    """Rectangle between distances d0..d1 *back* from ``pose`` (against its heading) and
    lateral offsets lat0..lat1 (left +) in the pose frame."""
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    pts = []
    for d, lat in ((d0, lat0), (d1, lat0), (d1, lat1), (d0, lat1)):
        pts.append((x - d * c - lat * s, y - d * s + lat * c))
    return Polygon(pts)


def interval(line: LineString, poly: Polygon) -> tuple[float, float] | None:
    """Arc-length interval of ``line`` inside ``poly`` (None if it does not cross it)."""
    inter = line.intersection(poly)
    if inter.is_empty:
        return None
    coords = shapely.get_coordinates(inter)
    s = line.project(shapely.points(coords))
    return float(np.min(s)), float(np.max(s))
