"""Map builder: roads and junctions -> a lane graph for the simulation and a map-expansion 1.3 JSON.

A city layout (``cities.py``) declares roads (centreline path, lanes per direction) and the
junctions their ends attach to. ``MapBuilder.build`` then derives everything else the way real
nuScenes maps are organised:

* lanes (one per lane per direction) and lane connectors through junctions (Dubins CSC paths),
  all with ``arcline_path_3`` and ``connectivity``;
* road segments (``is_intersection=True`` for junction areas), road blocks per direction,
  drivable area (union, with holes such as a roundabout island);
* ped crossings at junction arms and mid-block, walkways along every road with corner pieces;
* stop lines of the five types with their cues (TRAFFIC_LIGHT -> traffic_light_tokens,
  PED_CROSSING / TURN_STOP -> ped_crossing_tokens, STOP_SIGN / YIELD -> []);
* traffic lights per signalised approach (``from_road_block_token`` = the approach's block);
* lane and road dividers, car parks.

Which side traffic keeps to is a property of the map (``drive="right"`` for Boston, ``"left"``
for Singapore): it decides which side of the centreline each direction's lanes lie on, which
turn is the kerb-side (unprotected-free) one and which direction a roundabout circulates.
"""

from __future__ import annotations

import hashlib
import math
import uuid
from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import LineString, MultiPolygon, Point, Polygon

from pipeline.world.geometry import (
    Path,
    Pose,
    box_corners,
    connector,
    polyline_offset,
    strip_polygon,
    wrap,
)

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


def _rect(pose: Pose, d0: float, d1: float, lat0: float, lat1: float) -> Polygon:
    """Rectangle between distances d0..d1 *back* from ``pose`` (against its heading) and
    lateral offsets lat0..lat1 (left +) in the pose frame."""
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    pts = []
    for d, lat in ((d0, lat0), (d1, lat0), (d1, lat1), (d0, lat1)):
        pts.append((x - d * c - lat * s, y - d * s + lat * c))
    return Polygon(pts)


def _interval(line: LineString, poly: Polygon) -> tuple[float, float] | None:
    """Arc-length interval of ``line`` inside ``poly`` (None if it does not cross it)."""
    inter = line.intersection(poly)
    if inter.is_empty:
        return None
    coords = shapely.get_coordinates(inter)
    s = line.project(shapely.points(coords))
    return float(np.min(s)), float(np.max(s))


class MapBuilder:
    def __init__(self, name: str, drive: str):
        assert drive in ("right", "left")
        self.name, self.drive = name, drive
        self.side = -1 if drive == "right" else 1
        self.roads: list[Road] = []
        self.junctions: list[Junction] = []
        self.carpark_specs: list[tuple[str, tuple[float, float], float, float, float]] = []

    def tok(self, key: str) -> str:
        return map_token(self.name, key)

    # ---- declaration API -------------------------------------------------------------------
    def junction(
        self,
        key: str,
        control: str,
        crossings: bool = True,
        cycle=(14.0, 3.0, 2.0),
        roundabout=False,
    ) -> Junction:
        assert control in CONTROLS, control
        j = Junction(key, control, crossings=crossings, signal_cycle=cycle, roundabout=roundabout)
        j.token = self.tok(f"junction/{key}")
        self.junctions.append(j)
        return j

    def road(
        self,
        key: str,
        path: Path,
        n_fwd: int = 1,
        n_bwd: int = 1,
        speed: float = 13.0,
        start: Junction | None = None,
        end: Junction | None = None,
        midblock=(),
    ) -> Road:
        r = Road(key, path, n_fwd, n_bwd, speed, start, end, midblock=list(midblock))
        r.token = self.tok(f"road/{key}")
        r.block_fwd = self.tok(f"block/{key}/fwd")
        r.block_bwd = self.tok(f"block/{key}/bwd")
        self.roads.append(r)
        return r

    def carpark(
        self, key: str, centre: tuple[float, float], yaw: float, length: float, width: float
    ) -> None:
        self.carpark_specs.append((key, centre, yaw, length, width))

    # ---- build -----------------------------------------------------------------------------
    def build(self) -> WorldMap:
        lanes: dict[str, Lane] = {}
        crossings: dict[str, Crossing] = {}
        stoplines: list[StopLine] = []
        side = self.side
        for r in self.roads:
            r.pts = r.path.sample(0.5)
            fwd, bwd = r.offsets(side)
            # Forward lanes follow the road's path, backward lanes run against it.
            for tag, offsets, block, out in (("f", fwd, r.block_fwd, r.lanes_fwd), ("b", bwd, r.block_bwd, r.lanes_bwd)):
                for i, off in enumerate(offsets):
                    p = r.path.offset(off) if tag == "f" else r.path.offset(off).reversed()
                    ln = Lane(self.tok(f"lane/{r.key}/{tag}{i}"), p, p.sample(0.5), LANE_W, r.speed,
                              road=r, block_token=block)
                    out.append(ln)
                    lanes[ln.token] = ln

        # Arms: each road end attached to a junction.
        for r in self.roads:
            for j, at_end in ((r.end, True), (r.start, False)):
                if j is None:
                    continue
                ctl = j.arm_controls.get(r.key, j.control)
                arm = Arm(j, r, at_end, ctl)
                if at_end:
                    arm.pose = r.path.end
                    arm.incoming, arm.outgoing = list(r.lanes_fwd), list(r.lanes_bwd)
                else:
                    x, y, yaw = r.path.start
                    arm.pose = (x, y, wrap(yaw + math.pi))
                    arm.incoming, arm.outgoing = list(r.lanes_bwd), list(r.lanes_fwd)
                for ln in arm.incoming:
                    ln.arm_in = arm
                j.arms.append(arm)

        for j in self.junctions:
            self._build_junction(j, lanes, crossings, stoplines)

        # Mid-block crossings with PED_CROSSING stop lines in both directions.
        for r in self.roads:
            for k, sc in enumerate(r.midblock):
                x, y, yaw = r.path.trimmed(0, sc).end
                pose = (x, y, yaw)
                rr, ll = r.edges(side)
                poly = _rect(pose, -2.0, 2.0, rr - 0.2, ll + 0.2)
                cr = Crossing(self.tok(f"crossing/{r.key}/mid{k}"), poly, r, sc)
                crossings[cr.token] = cr
                fwd_off, bwd_off = r.offsets(side)
                for direction, offs, block in (
                    ("f", fwd_off, r.block_fwd),
                    ("b", bwd_off, r.block_bwd),
                ):
                    if not offs:
                        continue
                    lo, hi = min(offs) - LANE_W / 2, max(offs) + LANE_W / 2
                    if direction == "f":
                        poly_sl = _rect(pose, 3.0, 4.0, lo, hi)
                    else:
                        poly_sl = _rect(pose, -4.0, -3.0, lo, hi)
                    sl = StopLine(
                        self.tok(f"stopline/{r.key}/mid{k}/{direction}"),
                        "PED_CROSSING",
                        poly_sl,
                        block,
                        crossing_tokens=[cr.token],
                    )
                    stoplines.append(sl)
                    for ln in r.lanes_fwd if direction == "f" else r.lanes_bwd:
                        iv = _interval(LineString(ln.pts[:, :2]), poly_sl)
                        if iv:
                            ln.ped_stopline_s[cr.token] = iv[0] - STOP_MARGIN

        # Crossing intervals along every lane and connector.
        cross_list = list(crossings.values())
        tree = shapely.STRtree([c.polygon for c in cross_list])
        for ln in lanes.values():
            line = LineString(ln.pts[:, :2])
            for idx in tree.query(line, predicate="intersects"):
                cr = cross_list[int(idx)]
                iv = _interval(line, cr.polygon)
                if iv and iv[1] - iv[0] > 0.5:
                    ln.crossings.append((cr.token, iv[0], iv[1]))
            ln.crossings.sort(key=lambda c: c[1])

        carparks = []
        for key, centre, yaw, length, width in self.carpark_specs:
            pose = (
                centre[0] + length / 2 * math.cos(yaw),
                centre[1] + length / 2 * math.sin(yaw),
                yaw,
            )
            poly = _rect(pose, 0, length, -width / 2, width / 2)
            carparks.append(Carpark(self.tok(f"carpark/{key}"), centre, yaw, length, width, poly))

        walkways = self._walkways()
        ped_routes = self._ped_routes(crossings)
        wm = WorldMap(
            self.name,
            self.drive,
            lanes,
            self.roads,
            self.junctions,
            crossings,
            stoplines,
            carparks,
            walkways,
            {},
            ped_routes,
        )
        wm.expansion = _Expansion(self, wm).to_json()
        return wm

    def _build_junction(self, j: Junction, lanes, crossings, stoplines) -> None:
        side = self.side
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

        hull_pts = []
        for arm in j.arms:
            r_e, l_e = arm.edges(side)
            x, y, yaw = arm.pose
            for lat in (r_e, l_e):
                hull_pts.append((x - lat * math.sin(yaw), y + lat * math.cos(yaw)))
            has_crossing = j.crossings and not j.roundabout
            if has_crossing:
                poly = _rect(arm.pose, CROSSING_D[0], CROSSING_D[1], r_e - 0.2, l_e + 0.2)
                s_road = arm.road.path.length - 2.5 if arm.at_end else 2.5
                cr = Crossing(
                    self.tok(f"crossing/{j.key}/{arm.road.key}"), poly, arm.road, s_road, arm
                )
                crossings[cr.token] = cr
                arm.crossing = cr
            if arm.incoming:
                lats = [
                    arm.lateral(o)
                    for o in (
                        arm.road.offsets(side)[0] if arm.at_end else arm.road.offsets(side)[1]
                    )
                ]
                lo, hi = min(lats) - LANE_W / 2, max(lats) + LANE_W / 2
                d0, d1 = STOPLINE_WITH_CROSSING if has_crossing else STOPLINE_NO_CROSSING
                block = arm.road.block_fwd if arm.at_end else arm.road.block_bwd
                kind = {"signal": "TRAFFIC_LIGHT", "stop": "STOP_SIGN", "yield": "YIELD"}.get(
                    arm.control
                )
                if kind is not None:
                    sl = StopLine(
                        self.tok(f"stopline/{j.key}/{arm.road.key}"),
                        kind,
                        _rect(arm.pose, d0, d1, lo, hi),
                        block,
                    )
                    if kind == "TRAFFIC_LIGHT":
                        arm.light_token = self.tok(f"light/{j.key}/{arm.road.key}")
                        sl.light_tokens = [arm.light_token]
                    stoplines.append(sl)
                    arm.stopline = sl
                for ln in arm.incoming:
                    ln.stop_s = ln.length - d1 - STOP_MARGIN
            if arm.outgoing and has_crossing and j.control == "signal":
                lats = [
                    arm.lateral(o)
                    for o in (
                        arm.road.offsets(side)[1] if arm.at_end else arm.road.offsets(side)[0]
                    )
                ]
                lo, hi = min(lats) - LANE_W / 2, max(lats) + LANE_W / 2
                block = arm.road.block_bwd if arm.at_end else arm.road.block_fwd
                sl = StopLine(
                    self.tok(f"turnstop/{j.key}/{arm.road.key}"),
                    "TURN_STOP",
                    _rect(arm.pose, TURN_STOP_D[0], TURN_STOP_D[1], lo, hi),
                    block,
                    crossing_tokens=[arm.crossing.token],
                )
                stoplines.append(sl)
        j.polygon = shapely.convex_hull(shapely.multipoints(hull_pts))

        # Connectors.
        for a_in in j.arms:
            n = len(a_in.incoming)
            if n == 0:
                continue
            moves: list[tuple[str, Arm]] = []
            for a_out in j.arms:
                if a_out is a_in or a_out.road is a_in.road or not a_out.outgoing:
                    continue
                delta = wrap(a_out.outgoing[0].path.start[2] - a_in.pose[2])
                if abs(delta) < math.radians(50):
                    mv = "straight"
                elif (delta < 0) == (self.drive == "right"):
                    mv = "kerb"
                else:
                    mv = "far"
                moves.append((mv, a_out))
            has_straight = any(m == "straight" for m, _ in moves)
            for i, ln_in in enumerate(a_in.incoming):
                for mv, a_out in moves:
                    m = len(a_out.outgoing)
                    if n > 1 and has_straight:
                        ok = (
                            mv == "straight"
                            or (mv == "kerb" and i == n - 1)
                            or (mv == "far" and i == 0)
                        )
                    else:
                        ok = True
                    if not ok:
                        continue
                    if mv == "kerb":
                        o = m - 1 if i == n - 1 else min(i, m - 1)
                    elif mv == "far":
                        o = 0 if i == 0 else min(i, m - 1)
                    else:
                        o = min(i, m - 1)
                    ln_out = a_out.outgoing[o]
                    path = connector(ln_in.path.end, ln_out.path.start)
                    key = f"conn/{j.key}/{ln_in.token[:8]}/{ln_out.token[:8]}"
                    speed = min(ln_in.speed, ln_out.speed, 9.0)
                    c = Lane(
                        self.tok(key),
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
                    ln_in.outgoing.append(c.token)
                    ln_out.incoming.append(c.token)
                    lanes[c.token] = c
                    j.connectors.append(c)
        # Conservative conflicts: sweeps of a bus-sized box along each connector (incl. half a
        # length beyond both ends) that intersect.
        sweeps = [self._sweep(c) for c in j.connectors]
        for a in range(len(j.connectors)):
            for b in range(a + 1, len(j.connectors)):
                if (
                    sweeps[a].intersects(sweeps[b])
                    and sweeps[a].intersection(sweeps[b]).area > 0.05
                ):
                    j.connectors[a].conflicts.add(j.connectors[b].token)
                    j.connectors[b].conflicts.add(j.connectors[a].token)

    @staticmethod
    def _sweep(c: Lane) -> Polygon:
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

    def _walkways(self) -> list[Polygon]:
        side = self.side
        out = []
        for r in self.roads:
            rr, ll = r.edges(side)
            out.append(Polygon(strip_polygon(r.pts, ll + 3.3, ll + 0.3)))
            out.append(Polygon(strip_polygon(r.pts, rr - 0.3, rr - 3.3)))
        for j in self.junctions:
            if j.roundabout or len(j.arms) < 2:
                continue
            # Corner pieces between angularly adjacent arms.
            arms = sorted(j.arms, key=lambda a: (a.pose[2] + math.pi) % (2 * math.pi))
            for k, a in enumerate(arms):
                b = arms[(k + 1) % len(arms)]
                gap = (b.pose[2] - a.pose[2]) % (2 * math.pi)
                if len(arms) == 2 or gap > math.radians(200) or gap < 1e-3:
                    continue
                pts = []
                for arm, use_right in ((a, True), (b, False)):
                    r_e, l_e = arm.edges(side)
                    x, y, yaw = arm.pose
                    lats = (r_e - 0.3, r_e - 3.3) if use_right else (l_e + 0.3, l_e + 3.3)
                    for lat in lats:
                        pts.append((x - lat * math.sin(yaw), y + lat * math.cos(yaw)))
                poly = shapely.convex_hull(shapely.multipoints(pts))
                if poly.area > 1.0 and not poly.intersects(j.polygon.buffer(-0.2)):
                    out.append(poly)
        return out

    def _ped_routes(self, crossings: dict[str, Crossing]) -> list[dict]:
        """Pedestrian path templates: along one side of a road to a crossing, across it, and on
        along the other side. The simulation draws start/end distances per pedestrian."""
        side = self.side
        routes = []
        for cr in crossings.values():
            r = cr.road
            rr, ll = r.edges(side)
            routes.append(
                {"road": r.key, "crossing": cr.token, "s_c": cr.s_road, "lat": (ll + 1.8, rr - 1.8)}
            )
        return routes


class _Expansion:
    """Writes the map-expansion 1.3 JSON of a built map (shared, deduplicated nodes)."""

    def __init__(self, b: MapBuilder, wm: WorldMap):
        self.b, self.wm = b, wm
        self.nodes: dict[tuple[int, int], str] = {}
        self.node_list: list[dict] = []
        self.lines: list[dict] = []
        self.polygons: list[dict] = []
        self.counter = 0

    def node(self, x: float, y: float) -> str:
        key = (round(x * 100), round(y * 100))
        t = self.nodes.get(key)
        if t is None:
            t = self.b.tok(f"node/{key[0]}/{key[1]}")
            self.nodes[key] = t
            self.node_list.append({"token": t, "x": key[0] / 100, "y": key[1] / 100})
        return t

    def _dedup(self, toks: list[str]) -> list[str]:
        out = []
        for t in toks:
            if not out or out[-1] != t:
                out.append(t)
        if len(out) > 1 and out[0] == out[-1]:
            out.pop()
        return out

    def line(self, key: str, pts) -> str:
        t = self.b.tok(f"line/{key}")
        self.lines.append(
            {"token": t, "node_tokens": self._dedup([self.node(x, y) for x, y in pts])}
        )
        return t

    def polygon(self, key: str, poly: Polygon) -> str:
        # Drop collinear vertices of densely sampled straight parts (corners are kept, so
        # edge nodes shared between neighbouring lanes survive).
        poly = shapely.geometry.polygon.orient(poly.simplify(0.005), 1.0)
        t = self.b.tok(f"polygon/{key}")
        ext = self._dedup([self.node(x, y) for x, y in list(poly.exterior.coords)[:-1]])
        holes = [
            {"node_tokens": self._dedup([self.node(x, y) for x, y in list(h.coords)[:-1]])}
            for h in poly.interiors
        ]
        self.polygons.append({"token": t, "exterior_node_tokens": ext, "holes": holes})
        return t

    def to_json(self) -> dict:
        b, wm, side = self.b, self.wm, self.b.side
        out: dict = {"version": "1.3", "canvas_edge": [400.0, 400.0]}
        road_segment, road_block, lane, lane_connector = [], [], [], []
        lane_divider, road_divider, stop_line, ped_crossing, walkway, carpark, traffic_light = (
            [],
            [],
            [],
            [],
            [],
            [],
            [],
        )
        arcline, connectivity = {}, {}
        da_token = b.tok("drivable_area/0")

        area_polys = []
        for r in wm.roads:
            rr, ll = r.edges(side)
            seg_poly = Polygon(strip_polygon(r.pts, ll, rr))
            area_polys.append(seg_poly)
            road_segment.append(
                {
                    "token": r.token,
                    "polygon_token": self.polygon(f"seg/{r.key}", seg_poly),
                    "is_intersection": False,
                    "drivable_area_token": da_token,
                }
            )
            fwd_off, bwd_off = r.offsets(side)
            for lanes_, offs, block, key in (
                (r.lanes_fwd, fwd_off, r.block_fwd, "fwd"),
                (r.lanes_bwd, bwd_off, r.block_bwd, "bwd"),
            ):
                if not lanes_:
                    continue
                lo, hi = min(offs) - LANE_W / 2, max(offs) + LANE_W / 2
                bpoly = Polygon(strip_polygon(r.pts, hi, lo))
                road_block.append(
                    {
                        "token": block,
                        "polygon_token": self.polygon(f"block/{r.key}/{key}", bpoly),
                        "from_edge_line_token": self.line(
                            f"block/{r.key}/{key}/from", self._across(lanes_, 0)
                        ),
                        "to_edge_line_token": self.line(
                            f"block/{r.key}/{key}/to", self._across(lanes_, -1)
                        ),
                        "road_segment_token": r.token,
                    }
                )
            for ln in r.lanes_fwd + r.lanes_bwd:
                lane.append(self._lane_record(ln))
            # Lane dividers between same-direction neighbours, road divider on two-way roads.
            for lanes_, nm in ((r.lanes_fwd, "f"), (r.lanes_bwd, "b")):
                for i in range(len(lanes_) - 1):
                    a = lanes_[i].pts
                    off = -side * LANE_W / 2 if not r.one_way else -side * LANE_W / 2
                    pts2 = polyline_offset(a, off)[::6]
                    lt = self.line(f"ldiv/{r.key}/{nm}{i}", pts2)
                    lane_divider.append(
                        {
                            "token": b.tok(f"ldiv/{r.key}/{nm}{i}"),
                            "line_token": lt,
                            "lane_divider_segments": [
                                {
                                    "node_token": self.node(x, y),
                                    "segment_type": "DOUBLE_DASHED_WHITE",
                                }
                                for x, y in pts2
                            ],
                        }
                    )
            if not r.one_way:
                lt = self.line(f"rdiv/{r.key}", r.pts[::6, :2].tolist() + [r.pts[-1, :2].tolist()])
                road_divider.append(
                    {
                        "token": b.tok(f"rdiv/{r.key}"),
                        "line_token": lt,
                        "road_segment_token": r.token,
                    }
                )

        for j in wm.junctions:
            area_polys.append(j.polygon)
            road_segment.append(
                {
                    "token": j.token,
                    "polygon_token": self.polygon(f"junction/{j.key}", j.polygon),
                    "is_intersection": True,
                    "drivable_area_token": da_token,
                }
            )
            for c in j.connectors:
                poly = Polygon(strip_polygon(c.pts, c.width / 2, -c.width / 2)).buffer(0)
                if isinstance(poly, MultiPolygon):
                    poly = max(poly.geoms, key=lambda g: g.area)
                lane_connector.append(
                    {"token": c.token, "polygon_token": self.polygon(f"conn/{c.token}", poly)}
                )
            for arm in j.arms:
                if arm.light_token is None:
                    continue
                sl = arm.stopline
                x, y, yaw = arm.pose
                r_e, l_e = arm.edges(side)
                kerb = r_e - 1.0 if side < 0 else l_e + 1.0
                d = STOPLINE_WITH_CROSSING[1] if arm.crossing else STOPLINE_NO_CROSSING[1]
                px, py = (
                    x - d * math.cos(yaw) - kerb * math.sin(yaw),
                    y - d * math.sin(yaw) + kerb * math.cos(yaw),
                )
                fx, fy = px - math.cos(yaw), py - math.sin(yaw)  # faces the approaching traffic
                lt = self.line(f"light/{arm.light_token}", [(px, py), (fx, fy)])
                to_blocks = sorted(
                    {
                        (a.road.block_bwd if a.at_end else a.road.block_fwd)
                        for a in j.arms
                        if a is not arm and a.outgoing
                    }
                )
                items = [
                    {
                        "color": col,
                        "shape": "CIRCLE",
                        "rel_pos": {"tx": 0.0, "ty": 0.0, "tz": z, "rx": 0.0, "ry": 0.0, "rz": 0.0},
                        "to_road_block_tokens": to_blocks,
                    }
                    for col, z in (("RED", 0.6), ("YELLOW", 0.3), ("GREEN", 0.0))
                ]
                traffic_light.append(
                    {
                        "token": arm.light_token,
                        "line_token": lt,
                        "traffic_light_type": "VERTICAL",
                        "from_road_block_token": sl.block_token,
                        "items": items,
                        "pose": {
                            "tx": px,
                            "ty": py,
                            "tz": 4.5,
                            "rx": 0.0,
                            "ry": 0.0,
                            "rz": wrap(yaw + math.pi),
                        },
                    }
                )

        for ln in wm.lanes.values():
            arcline[ln.token] = ln.path.arclines()
            connectivity[ln.token] = {"incoming": list(ln.incoming), "outgoing": list(ln.outgoing)}

        for cr in wm.crossings.values():
            ped_crossing.append(
                {
                    "token": cr.token,
                    "polygon_token": self.polygon(f"crossing/{cr.token}", cr.polygon),
                    "road_segment_token": cr.road.token,
                }
            )
        for sl in wm.stoplines:
            stop_line.append(
                {
                    "token": sl.token,
                    "polygon_token": self.polygon(f"stopline/{sl.token}", sl.polygon),
                    "stop_line_type": sl.kind,
                    "ped_crossing_tokens": list(sl.crossing_tokens),
                    "traffic_light_tokens": list(sl.light_tokens),
                    "road_block_token": sl.block_token,
                }
            )
        for k, w in enumerate(wm.walkways):
            walkway.append(
                {"token": b.tok(f"walkway/{k}"), "polygon_token": self.polygon(f"walkway/{k}", w)}
            )
        for cp in wm.carparks:
            # Nearest road block: the block of the road closest to the car park.
            best = min(wm.roads, key=lambda r: LineString(r.pts[:, :2]).distance(cp.polygon))
            cp.block_token = best.block_fwd
            carpark.append(
                {
                    "token": cp.token,
                    "polygon_token": self.polygon(f"carpark/{cp.token}", cp.polygon),
                    "orientation": cp.yaw,
                    "road_block_token": cp.block_token,
                }
            )
            area_polys.append(cp.polygon)

        da = shapely.union_all([p.buffer(0.05, join_style=2) for p in area_polys]).buffer(
            -0.05, join_style=2
        )
        geoms = list(da.geoms) if isinstance(da, MultiPolygon) else [da]
        da_polys = [self.polygon(f"drivable/{k}", g.simplify(0.05)) for k, g in enumerate(geoms)]
        out.update(
            {
                "polygon": self.polygons,
                "line": self.lines,
                "node": self.node_list,
                "drivable_area": [{"token": da_token, "polygon_tokens": da_polys}],
                "road_segment": road_segment,
                "road_block": road_block,
                "lane": lane,
                "ped_crossing": ped_crossing,
                "walkway": walkway,
                "stop_line": stop_line,
                "carpark_area": carpark,
                "road_divider": road_divider,
                "lane_divider": lane_divider,
                "traffic_light": traffic_light,
                "lane_connector": lane_connector,
                "arcline_path_3": arcline,
                "connectivity": connectivity,
            }
        )
        return out

    def _across(self, lanes_: list[Lane], idx: int) -> list[tuple[float, float]]:
        """Edge line across a group of adjacent lanes at their start (0) or end (-1)."""
        pts = []
        for ln in lanes_:
            p = ln.pts[[idx]]
            pts.append(tuple(polyline_offset(p, LANE_W / 2)[0]))
            pts.append(tuple(polyline_offset(p, -LANE_W / 2)[0]))
        pts.sort(key=lambda q: (q[0], q[1]))
        return [pts[0], pts[-1]] if len(pts) > 2 else pts

    def _lane_record(self, ln: Lane) -> dict:
        pts = ln.pts
        poly = Polygon(strip_polygon(pts, LANE_W / 2, -LANE_W / 2))
        left = polyline_offset(pts, LANE_W / 2)[::8]
        right = polyline_offset(pts, -LANE_W / 2)[::8]
        return {
            "token": ln.token,
            "polygon_token": self.polygon(f"lane/{ln.token}", poly),
            "lane_type": "CAR",
            "from_edge_line_token": self.line(
                f"lane/{ln.token}/from", [tuple(left[0]), tuple(right[0])]
            ),
            "to_edge_line_token": self.line(
                f"lane/{ln.token}/to",
                [
                    tuple(polyline_offset(pts[[-1]], LANE_W / 2)[0]),
                    tuple(polyline_offset(pts[[-1]], -LANE_W / 2)[0]),
                ],
            ),
            "left_lane_divider_segments": [
                {"node_token": self.node(x, y), "segment_type": "DOUBLE_DASHED_WHITE"}
                for x, y in left
            ],
            "right_lane_divider_segments": [
                {"node_token": self.node(x, y), "segment_type": "NIL"} for x, y in right
            ],
        }


__all__ = [
    "MapBuilder",
    "WorldMap",
    "Lane",
    "Road",
    "Junction",
    "Arm",
    "Crossing",
    "StopLine",
    "Carpark",
    "map_token",
    "Point",
]
