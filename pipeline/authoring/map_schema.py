"""The nuScenes map-expansion 1.3 schema, written down as data for the retrieval corpus.

The devkit does not describe its JSON schema in code (records are plain dicts), so the layer
fields, their meanings and the stop-line types / cues are stated here once. Each entry becomes one
retrieval passage; the ``about`` sentence says in plain words what the layer is *for*, so that a
natural-language rule ("stop at red lights") finds the layers it needs. ``rule_access`` says how a
rule reaches the layer through ``RuleContext`` (see ``pipeline.rulekit.api``), or that it cannot:
a rule imports only what ``static_check.ALLOWED_IMPORTS`` allows (no devkit), and sees the map
only as ``ctx.map`` (:mod:`pipeline.rulekit.mapindex`: the indexed polygon layers and the
``traffic_light`` lines), so whatever needs a ``NuScenesMap`` method is out of its reach.

Sources: the devkit's ``map_api.py`` (``_load_layers``, ``_get_stop_line_cue``, ``get_map_mask``)
and the map-expansion 1.3 JSON files.
"""

from __future__ import annotations

from pipeline.authoring.static_check import ALLOWED_IMPORTS

#: What ``rule_access`` says of a layer a rule cannot reach.
_NO_DEVKIT = ("a rule cannot call the devkit (it may import only " + ", ".join(ALLOWED_IMPORTS)
              + ")")

#: One entry per layer: kind (polygon / line / geometric / graph), about, fields, rule_access.
LAYERS: dict[str, dict] = {
    "drivable_area": {
        "kind": "polygon",
        "about": (
            "Drivable area: the road surface where vehicles may drive. A trajectory that leaves "
            "the drivable area goes off-road (onto sidewalks, buildings, grass). Rules about "
            "staying on the road, road boundaries, off-road driving use this layer."
        ),
        "fields": {
            "token": "record token",
            "polygon_tokens": "LIST of polygon tokens (one drivable area may have several polygons)",
        },
        "rule_access": (
            "ctx.map['drivable_area'].geoms holds one entry per polygon (a record with several "
            "polygon_tokens appears once per polygon, its token and record repeated); "
            "area = ctx.map['drivable_area'].union() gives one geometry; test paths or footprints "
            "with shapely.covered_by(ctx.paths, area) / shapely.within(ctx.footprints, area)."
        ),
    },
    "road_segment": {
        "kind": "polygon",
        "about": (
            "Road segment: a stretch of road between intersections, or an intersection itself. "
            "is_intersection=True marks the intersection area (junction) where right-of-way, "
            "stop signs, yield and turning rules apply."
        ),
        "fields": {
            "token": "record token",
            "polygon_token": "polygon of the segment",
            "is_intersection": "bool: True if the segment is an intersection (junction box)",
            "drivable_area_token": "drivable area the segment belongs to",
        },
        "rule_access": (
            "seg = ctx.map['road_segment']; inter = seg.field('is_intersection').astype(bool); "
            "seg.union(np.flatnonzero(inter)) is the union of intersection areas."
        ),
    },
    "road_block": {
        "kind": "polygon",
        "about": (
            "Road block: a piece of a road segment with one driving direction, between two edge "
            "lines. Stop lines and traffic lights refer to road blocks to say which direction of "
            "traffic they control."
        ),
        "fields": {
            "token": "record token",
            "polygon_token": "polygon",
            "from_edge_line_token": "line where traffic enters the block",
            "to_edge_line_token": "line where traffic leaves the block",
            "road_segment_token": "parent road segment",
        },
        "rule_access": "ctx.map['road_block'] (geoms, records); join on stop_line.road_block_token.",
    },
    "lane": {
        "kind": "polygon",
        "about": (
            "Lane: a driving lane with a direction of travel, its polygon, its start and end edge "
            "lines and the divider markings on its left and right. Rules about lane keeping, wrong-"
            "way driving and lane changes across solid lines use lanes and their dividers."
        ),
        "fields": {
            "token": "record token",
            "polygon_token": "polygon",
            "lane_type": "CAR (or other lane kinds in real maps)",
            "from_edge_line_token": "entry edge line",
            "to_edge_line_token": "exit edge line",
            "left_lane_divider_segments": "list of {node_token, segment_type} along the left edge",
            "right_lane_divider_segments": "list of {node_token, segment_type} along the right edge",
        },
        "rule_access": (
            "ctx.map['lane'] geoms (lane polygons) and records. Centre lines and lane headings "
            "(NuScenesMap.discretize_lanes, get_arcline_path) are not reachable: " + _NO_DEVKIT
            + "; the travel direction through a stop line a lane crosses is in the stop "
            "line's record (_approach_yaw)."
        ),
        "values": {
            "segment_type": [
                "NIL", "DOUBLE_DASHED_WHITE", "SINGLE_SOLID_WHITE", "SINGLE_SOLID_YELLOW",
                "SINGLE_ZIGZAG_WHITE", "DOUBLE_SOLID_WHITE",
            ],
        },
    },
    "lane_connector": {
        "kind": "polygon",
        "about": (
            "Lane connector: the path through an intersection joining an incoming lane to an "
            "outgoing lane (straight, left turn, right turn). Searchable but not rendered."
        ),
        "fields": {"token": "record token", "polygon_token": "polygon (may be empty)"},
        "rule_access": ("ctx.map['lane_connector'] (geoms, records); the lane graph "
                        "(connectivity, arcline_path_3) is not reachable: " + _NO_DEVKIT + "."),
    },
    "ped_crossing": {
        "kind": "polygon",
        "about": (
            "Pedestrian crossing (crosswalk, zebra crossing): the area where pedestrians cross the "
            "road. Vehicles must yield to pedestrians on or entering a crossing; rules about "
            "crosswalks, pedestrians crossing the street and pedestrian priority use this layer."
        ),
        "fields": {
            "token": "record token",
            "polygon_token": "polygon of the crossing",
            "road_segment_token": "road segment the crossing lies on",
        },
        "rule_access": (
            "pc = ctx.map['ped_crossing']; pedestrians are ctx.agents with is_pedestrian; "
            "occupied crossings: shapely.intersects(pc.geoms[:, None], ctx.agents.boxes[None, "
            "ctx.agents.is_pedestrian]).any(1); crossed by a path: shapely.intersects(ctx.paths, poly)."
        ),
    },
    "walkway": {
        "kind": "polygon",
        "about": (
            "Walkway: sidewalks and footpaths for pedestrians, next to the road. Vehicles must not "
            "drive on walkways."
        ),
        "fields": {"token": "record token", "polygon_token": "polygon"},
        "rule_access": "ctx.map['walkway'].geoms",
    },
    "stop_line": {
        "kind": "polygon",
        "about": (
            "Stop line: the place where a vehicle must stop or wait before entering: at a red "
            "traffic light, at a stop sign, at a yield (give-way) line, before a pedestrian "
            "crossing or before turning across traffic. stop_line_type says which; the cue says "
            "what controls it (traffic lights or pedestrian crossings)."
        ),
        "fields": {
            "token": "record token",
            "polygon_token": "polygon of the stop line (a thin strip across the lane)",
            "stop_line_type": "one of PED_CROSSING, TURN_STOP, TRAFFIC_LIGHT, STOP_SIGN, YIELD",
            "ped_crossing_tokens": "ped crossings this line protects (PED_CROSSING, TURN_STOP)",
            "traffic_light_tokens": "traffic lights that control this line (TRAFFIC_LIGHT)",
            "road_block_token": "road block (direction of traffic) the line applies to",
        },
        "values": {
            "stop_line_type": {
                "PED_CROSSING": "stop before a pedestrian crossing when pedestrians are on it; cue = ped_crossing_tokens",
                "TURN_STOP": "stop before turning across a pedestrian crossing; cue = ped_crossing_tokens",
                "TRAFFIC_LIGHT": "stop here when the light is red (traffic signal); cue = traffic_light_tokens",
                "STOP_SIGN": "stop sign: come to a full stop, then proceed when the intersection is clear; cue = []",
                "YIELD": "yield / give way to crossing traffic at the intersection; cue = []",
            },
        },
        "rule_access": (
            "sl = ctx.map['stop_line']; types = sl.field('stop_line_type'); "
            "idx = np.flatnonzero(types == 'STOP_SIGN'); "
            "hits = ctx.map.query('stop_line', ctx.paths)  # [2, P] (anchor, stop line) pairs. "
            "The devkit resolves the cue with NuScenesMap._get_stop_line_cue: ped crossings for "
            "PED_CROSSING/TURN_STOP, traffic lights for TRAFFIC_LIGHT, [] for STOP_SIGN and YIELD."
        ),
    },
    "carpark_area": {
        "kind": "polygon",
        "about": "Car park (parking lot) area where vehicles park; orientation is the parking direction.",
        "fields": {
            "token": "record token",
            "polygon_token": "polygon",
            "orientation": "parking direction (rad)",
            "road_block_token": "road block giving access",
        },
        "rule_access": "ctx.map['carpark_area']",
    },
    "road_divider": {
        "kind": "line",
        "about": (
            "Road divider: the line separating the two driving directions of a road (centre line). "
            "Crossing it means driving on the wrong side of the road."
        ),
        "fields": {
            "token": "record token",
            "line_token": "line geometry",
            "road_segment_token": "road segment",
        },
        "rule_access": "not in ctx.map and not reachable (NuScenesMap.extract_line): " + _NO_DEVKIT + ".",
    },
    "lane_divider": {
        "kind": "line",
        "about": (
            "Lane divider: painted line between lanes of the same direction; segment_type says "
            "whether it is dashed (may cross) or solid (must not cross)."
        ),
        "fields": {
            "token": "record token",
            "line_token": "line geometry",
            "lane_divider_segments": "list of {node_token, segment_type}",
        },
        "rule_access": "not in ctx.map and not reachable (NuScenesMap.extract_line): " + _NO_DEVKIT + ".",
    },
    "traffic_light": {
        "kind": "line",
        "about": (
            "Traffic light (traffic signal): its position and facing, which road block it controls "
            "and the bulbs it has (red, yellow, green; circle or arrow). The map has no light "
            "state: whether a light is red must be inferred from behaviour (stopped vehicles at "
            "the stop line) or given to the rule."
        ),
        "fields": {
            "token": "record token",
            "line_token": "2-node line: light position -> facing direction",
            "traffic_light_type": "VERTICAL or HORIZONTAL",
            "from_road_block_token": "road block whose traffic the light controls",
            "items": "list of bulbs {color RED/YELLOW/GREEN, shape CIRCLE/LEFT/RIGHT/UP, rel_pos, to_road_block_tokens}",
            "pose": "{tx, ty, tz, rx, ry, rz} position and orientation",
        },
        "rule_access": (
            "ctx.map['traffic_light'] (when the map has lights): geoms are the 2-node "
            "LineStrings, records the fields above; reached from a stop line through "
            "stop_line.traffic_light_tokens (TRAFFIC_LIGHT type). get_map_mask and the "
            "rasterizers skip this layer."
        ),
    },
    "node": {
        "kind": "geometric",
        "about": "Node: a 2-D map point; lines and polygons are lists of node tokens.",
        "fields": {"token": "record token", "x": "metres east", "y": "metres north"},
        "rule_access": "geometry is already resolved into shapely objects in ctx.map.",
    },
    "line": {
        "kind": "geometric",
        "about": "Line: a polyline of nodes used by divider, traffic-light and edge lines.",
        "fields": {"token": "record token", "node_tokens": "ordered node tokens"},
        "rule_access": ("resolved into the geometries of ctx.map; NuScenesMap.extract_line is not "
                        "reachable: " + _NO_DEVKIT + "."),
    },
    "polygon": {
        "kind": "geometric",
        "about": "Polygon: exterior ring of nodes plus holes; used by all polygon layers.",
        "fields": {
            "token": "record token",
            "exterior_node_tokens": "outer ring",
            "holes": "list of {node_tokens}",
        },
        "rule_access": ("resolved into the geometries of ctx.map (holes kept); "
                        "NuScenesMap.extract_polygon is not reachable: " + _NO_DEVKIT + "."),
    },
    "arcline_path_3": {
        "kind": "graph",
        "about": (
            "Arcline paths: the centre line of every lane and lane connector as circular arcs and "
            "straight pieces (Dubins-style shapes LSL, LSR, RSL, RSR, LRL, RLR); used for lane "
            "direction, heading and following the lane."
        ),
        "fields": {
            "<lane_or_connector_token>": "list of {start_pose [x, y, yaw], end_pose, shape, radius, segment_length [3]}",
        },
        "rule_access": ("not reachable (NuScenesMap.get_arcline_path, discretize_lanes): "
                        + _NO_DEVKIT + "; a stop line a lane crosses carries that lane's heading "
                        "in its record (_approach_yaw)."),
    },
    "connectivity": {
        "kind": "graph",
        "about": "Lane graph: for each lane or connector, the incoming and outgoing lanes.",
        "fields": {"<token>": "{incoming: [tokens], outgoing: [tokens]}"},
        "rule_access": ("not reachable (NuScenesMap.get_incoming_lane_ids / get_outgoing_lane_ids): "
                        + _NO_DEVKIT + "."),
    },
}

#: Top-level facts of the map file format (one passage).
FORMAT_NOTES = (
    "nuScenes map expansion 1.3: one JSON per location under maps/expansion/<location>.json "
    "(boston-seaport, singapore-onenorth, singapore-hollandvillage, singapore-queenstown). "
    "Top-level keys: version ('1.3'), canvas_edge [w, h] in metres, the geometric layers node/line/"
    "polygon, the polygon layers, the line layers and the lane graph (arcline_path_3, connectivity). "
    "Coordinates are metres in the global map frame (x east, y north). Singapore maps drive on the "
    "left, Boston on the right. Tokens are strings; records are dicts. A rule never sees the files "
    "or a NuScenesMap: it gets ctx.map (RuleContext), built by the labeller from the polygon "
    "layers and the traffic_light lines; the NuScenesMap methods in this corpus are how that "
    "index is built, not calls a rule can make: " + _NO_DEVKIT + "."
)
