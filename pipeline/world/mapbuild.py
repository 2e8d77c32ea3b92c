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

Modules: the records and constants live in ``mapmodel.py`` (all re-exported here), the junction
derivation (signal groups, arm stop lines, connectors, conflicts) in ``junctionbuild.py`` and
the map-expansion JSON writer in ``expansion.py``; this module owns the declaration API and the
road-level build phases (lanes, arms, mid-block crossings, crossing intervals, car parks,
walkways, pedestrian routes).
"""

from __future__ import annotations

import math

import shapely
from shapely.geometry import LineString, Point, Polygon

from pipeline.world.expansion import Expansion
from pipeline.world.geometry import Path, strip_polygon, wrap
from pipeline.world.junctionbuild import build_junction
from pipeline.world.mapmodel import (
    CONTROLS,
    CROSSING_D,
    LANE_W,
    STOP_MARGIN,
    STOPLINE_NO_CROSSING,
    STOPLINE_WITH_CROSSING,
    SWEEP_VEHICLE,
    TURN_STOP_D,
    Arm,
    Carpark,
    Crossing,
    Junction,
    Lane,
    Road,
    StopLine,
    WorldMap,
    interval,
    map_token,
    rect,
)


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
        self._road_lanes(lanes)
        self._arms()
        for j in self.junctions:
            build_junction(self, j, lanes, crossings, stoplines)
        self._midblock_crossings(crossings, stoplines)
        self._crossing_intervals(lanes, crossings)
        carparks = self._carparks()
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
        wm.expansion = Expansion(self, wm).to_json()
        return wm

    def _road_lanes(self, lanes: dict[str, Lane]) -> None:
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

    def _arms(self) -> None:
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

    def _midblock_crossings(self, crossings: dict[str, Crossing], stoplines: list[StopLine]) -> None:
        # Mid-block crossings with PED_CROSSING stop lines in both directions.
        side = self.side
        for r in self.roads:
            for k, sc in enumerate(r.midblock):
                x, y, yaw = r.path.trimmed(0, sc).end
                pose = (x, y, yaw)
                rr, ll = r.edges(side)
                poly = rect(pose, -2.0, 2.0, rr - 0.2, ll + 0.2)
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
                        poly_sl = rect(pose, 3.0, 4.0, lo, hi)
                    else:
                        poly_sl = rect(pose, -4.0, -3.0, lo, hi)
                    sl = StopLine(
                        self.tok(f"stopline/{r.key}/mid{k}/{direction}"),
                        "PED_CROSSING",
                        poly_sl,
                        block,
                        crossing_tokens=[cr.token],
                    )
                    stoplines.append(sl)
                    for ln in r.lanes_fwd if direction == "f" else r.lanes_bwd:
                        iv = interval(LineString(ln.pts[:, :2]), poly_sl)
                        if iv:
                            ln.ped_stopline_s[cr.token] = iv[0] - STOP_MARGIN

    @staticmethod
    def _crossing_intervals(lanes: dict[str, Lane], crossings: dict[str, Crossing]) -> None:
        # Crossing intervals along every lane and connector.
        cross_list = list(crossings.values())
        tree = shapely.STRtree([c.polygon for c in cross_list])
        for ln in lanes.values():
            line = LineString(ln.pts[:, :2])
            for idx in tree.query(line, predicate="intersects"):
                cr = cross_list[int(idx)]
                iv = interval(line, cr.polygon)
                if iv and iv[1] - iv[0] > 0.5:
                    ln.crossings.append((cr.token, iv[0], iv[1]))
            ln.crossings.sort(key=lambda c: c[1])

    def _carparks(self) -> list[Carpark]:
        carparks = []
        for key, centre, yaw, length, width in self.carpark_specs:
            pose = (
                centre[0] + length / 2 * math.cos(yaw),
                centre[1] + length / 2 * math.sin(yaw),
                yaw,
            )
            poly = rect(pose, 0, length, -width / 2, width / 2)
            carparks.append(Carpark(self.tok(f"carpark/{key}"), centre, yaw, length, width, poly))
        return carparks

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
    # constants of the map model, importable from here as before the split
    "LANE_W",
    "CROSSING_D",
    "STOPLINE_WITH_CROSSING",
    "STOPLINE_NO_CROSSING",
    "TURN_STOP_D",
    "STOP_MARGIN",
    "SWEEP_VEHICLE",
    "CONTROLS",
]
