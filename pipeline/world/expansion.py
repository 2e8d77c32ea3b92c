"""Map-expansion 1.3 JSON of a built map: one writer method per layer (or group of layers).

The writer shares nodes between records (a node per centimetre grid point) and emits the layers
in a fixed order, road by road (segment, blocks, lanes, dividers), then junction by junction
(segment, lane connectors, traffic lights), then the lane graph, crossings, stop lines,
walkways, car parks and last the drivable area (the union of every segment, junction and car
park polygon). That order fixes the order of the shared node / line / polygon lists, so it is
part of the output: keep it when changing a layer.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import shapely
from shapely.geometry import LineString, MultiPolygon, Polygon

from pipeline.world.geometry import polyline_offset, strip_polygon, wrap
from pipeline.world.mapmodel import (
    LANE_W,
    STOPLINE_NO_CROSSING,
    STOPLINE_WITH_CROSSING,
    Arm,
    Junction,
    Lane,
    Road,
    WorldMap,
)

if TYPE_CHECKING:
    from pipeline.world.mapbuild import MapBuilder

# Record lists of the layers, in the order the JSON lists them after polygon, line, node and
# drivable_area.
LAYERS = (
    "road_segment",
    "road_block",
    "lane",
    "ped_crossing",
    "walkway",
    "stop_line",
    "carpark_area",
    "road_divider",
    "lane_divider",
    "traffic_light",
    "lane_connector",
)


class Expansion:
    """Writes the map-expansion 1.3 JSON of a built map (shared, deduplicated nodes)."""

    def __init__(self, b: MapBuilder, wm: WorldMap):
        self.b, self.wm = b, wm
        self.nodes: dict[tuple[int, int], str] = {}
        self.node_list: list[dict] = []
        self.lines: list[dict] = []
        self.polygons: list[dict] = []
        self.counter = 0
        self.layers: dict[str, list[dict]] = {k: [] for k in LAYERS}
        self.area_polys: list[Polygon] = []  # the drivable area is the union of these
        self.da_token = b.tok("drivable_area/0")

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
        wm = self.wm
        out: dict = {"version": "1.3", "canvas_edge": [400.0, 400.0]}
        for r in wm.roads:
            self._road(r)
        for j in wm.junctions:
            self._junction(j)
        arcline, connectivity = self._lane_graph()
        self._ped_crossings()
        self._stop_lines()
        self._walkways()
        self._carparks()
        da_polys = self._drivable_area()
        layers = self.layers
        out.update(
            {
                "polygon": self.polygons,
                "line": self.lines,
                "node": self.node_list,
                "drivable_area": [{"token": self.da_token, "polygon_tokens": da_polys}],
                **{k: layers[k] for k in LAYERS},
                "arcline_path_3": arcline,
                "connectivity": connectivity,
            }
        )
        return out

    # ---- roads -----------------------------------------------------------------------------
    def _road(self, r: Road) -> None:
        """A road's segment, its blocks (one per direction), lanes and dividers."""
        rr, ll = r.edges(self.b.side)
        seg_poly = Polygon(strip_polygon(r.pts, ll, rr))
        self.area_polys.append(seg_poly)
        self.layers["road_segment"].append(
            {
                "token": r.token,
                "polygon_token": self.polygon(f"seg/{r.key}", seg_poly),
                "is_intersection": False,
                "drivable_area_token": self.da_token,
            }
        )
        self._road_blocks(r)
        for ln in r.lanes_fwd + r.lanes_bwd:
            self.layers["lane"].append(self._lane_record(ln))
        self._dividers(r)

    def _road_blocks(self, r: Road) -> None:
        fwd_off, bwd_off = r.offsets(self.b.side)
        for lanes_, offs, block, key in (
            (r.lanes_fwd, fwd_off, r.block_fwd, "fwd"),
            (r.lanes_bwd, bwd_off, r.block_bwd, "bwd"),
        ):
            if not lanes_:
                continue
            lo, hi = min(offs) - LANE_W / 2, max(offs) + LANE_W / 2
            bpoly = Polygon(strip_polygon(r.pts, hi, lo))
            self.layers["road_block"].append(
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

    def _dividers(self, r: Road) -> None:
        # Lane dividers between same-direction neighbours, road divider on two-way roads.
        b, side = self.b, self.b.side
        for lanes_, nm in ((r.lanes_fwd, "f"), (r.lanes_bwd, "b")):
            for i in range(len(lanes_) - 1):
                a = lanes_[i].pts
                off = -side * LANE_W / 2 if not r.one_way else -side * LANE_W / 2
                pts2 = polyline_offset(a, off)[::6]
                lt = self.line(f"ldiv/{r.key}/{nm}{i}", pts2)
                self.layers["lane_divider"].append(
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
            self.layers["road_divider"].append(
                {
                    "token": b.tok(f"rdiv/{r.key}"),
                    "line_token": lt,
                    "road_segment_token": r.token,
                }
            )

    # ---- junctions -------------------------------------------------------------------------
    def _junction(self, j: Junction) -> None:
        """A junction's (intersection) segment, its lane connectors and traffic lights."""
        self.area_polys.append(j.polygon)
        self.layers["road_segment"].append(
            {
                "token": j.token,
                "polygon_token": self.polygon(f"junction/{j.key}", j.polygon),
                "is_intersection": True,
                "drivable_area_token": self.da_token,
            }
        )
        for c in j.connectors:
            poly = Polygon(strip_polygon(c.pts, c.width / 2, -c.width / 2)).buffer(0)
            if isinstance(poly, MultiPolygon):
                poly = max(poly.geoms, key=lambda g: g.area)
            self.layers["lane_connector"].append(
                {"token": c.token, "polygon_token": self.polygon(f"conn/{c.token}", poly)}
            )
        for arm in j.arms:
            if arm.light_token is None:
                continue
            self.layers["traffic_light"].append(self._traffic_light(j, arm))

    def _traffic_light(self, j: Junction, arm: Arm) -> dict:
        """The light of a signalised approach: on the kerb side at its stop line, facing the
        approaching traffic, controlling the approach's block towards every other exit."""
        side = self.b.side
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
        return {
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

    # ---- lane graph, crossings, stop lines, walkways, car parks, drivable area -------------
    def _lane_graph(self) -> tuple[dict, dict]:
        """``arcline_path_3`` and ``connectivity`` of every lane and connector."""
        arcline, connectivity = {}, {}
        for ln in self.wm.lanes.values():
            arcline[ln.token] = ln.path.arclines()
            connectivity[ln.token] = {"incoming": list(ln.incoming), "outgoing": list(ln.outgoing)}
        return arcline, connectivity

    def _ped_crossings(self) -> None:
        for cr in self.wm.crossings.values():
            self.layers["ped_crossing"].append(
                {
                    "token": cr.token,
                    "polygon_token": self.polygon(f"crossing/{cr.token}", cr.polygon),
                    "road_segment_token": cr.road.token,
                }
            )

    def _stop_lines(self) -> None:
        for sl in self.wm.stoplines:
            self.layers["stop_line"].append(
                {
                    "token": sl.token,
                    "polygon_token": self.polygon(f"stopline/{sl.token}", sl.polygon),
                    "stop_line_type": sl.kind,
                    "ped_crossing_tokens": list(sl.crossing_tokens),
                    "traffic_light_tokens": list(sl.light_tokens),
                    "road_block_token": sl.block_token,
                }
            )

    def _walkways(self) -> None:
        for k, w in enumerate(self.wm.walkways):
            self.layers["walkway"].append(
                {
                    "token": self.b.tok(f"walkway/{k}"),
                    "polygon_token": self.polygon(f"walkway/{k}", w),
                }
            )

    def _carparks(self) -> None:
        wm = self.wm
        for cp in wm.carparks:
            # Nearest road block: the block of the road closest to the car park.
            best = min(wm.roads, key=lambda r: LineString(r.pts[:, :2]).distance(cp.polygon))
            cp.block_token = best.block_fwd
            self.layers["carpark_area"].append(
                {
                    "token": cp.token,
                    "polygon_token": self.polygon(f"carpark/{cp.token}", cp.polygon),
                    "orientation": cp.yaw,
                    "road_block_token": cp.block_token,
                }
            )
            self.area_polys.append(cp.polygon)

    def _drivable_area(self) -> list[str]:
        """Polygon tokens of the drivable area: the union of segments, junctions and car parks
        (grown and shrunk by 5 cm so that touching pieces merge)."""
        da = shapely.union_all([p.buffer(0.05, join_style=2) for p in self.area_polys]).buffer(
            -0.05, join_style=2
        )
        geoms = list(da.geoms) if isinstance(da, MultiPolygon) else [da]
        return [self.polygon(f"drivable/{k}", g.simplify(0.05)) for k, g in enumerate(geoms)]

    # ---- record helpers --------------------------------------------------------------------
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
