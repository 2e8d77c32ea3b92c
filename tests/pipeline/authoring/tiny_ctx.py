"""A hand-built RuleContext (no devkit): a straight road, one crosswalk, one stop line.

Road: drivable area x in [-5, 5] (N-S road), the agent at the origin heading north (+y global),
crosswalk y in [20, 24], a STOP_SIGN stop line y in [18, 18.5]. Anchors go straight north at
constant speeds 0..9 m/s, plus some that veer off the road to the east.
"""

from __future__ import annotations

import math

import numpy as np
import shapely

from pipeline.rulekit.api import Agents, RuleContext, TargetAgent
from pipeline.rulekit.mapindex import map_index_from_geoms


def tiny_map():
    return map_index_from_geoms("boston-seaport", {
        "drivable_area": [{"token": "da", "polygon": [[-5, -50], [5, -50], [5, 80], [-5, 80]]}],
        "ped_crossing": [{"token": "pc", "polygon": [[-5, 20], [5, 20], [5, 24], [-5, 24]],
                          "road_segment_token": "rs"}],
        "stop_line": [{"token": "sl", "polygon": [[0, 18], [5, 18], [5, 18.5], [0, 18.5]],
                       "stop_line_type": "STOP_SIGN", "ped_crossing_tokens": [],
                       "traffic_light_tokens": [], "road_block_token": "rb"}],
        "road_segment": [{"token": "rs", "polygon": [[-5, -50], [5, -50], [5, 80], [-5, 80]],
                          "is_intersection": False, "drivable_area_token": "da"}],
    })


def tiny_anchors() -> np.ndarray:
    """[K=16, 12, 2] agent frame (x right, y forward): 10 straight at 0..9 m/s, 6 veering right."""
    t = np.arange(1, 13) * 0.5
    straight = [np.stack([np.zeros(12), v * t], 1) for v in range(10)]
    veer = [np.stack([a * t ** 2, 5.0 * t], 1) for a in (0.2, 0.4, 0.6, 0.8, 1.0, 1.2)]
    return np.array(straight + veer, dtype=float)


def tiny_context(with_pedestrian: bool = True) -> RuleContext:
    local = tiny_anchors()
    glob = local.copy()  # heading north: agent frame == global frame (x right = east)
    paths = np.array([shapely.LineString(np.vstack([[0.0, 0.0], a])) for a in glob])
    fps = shapely.buffer(paths, 1.0)
    box = shapely.box(-1, -2.25, 1, 2.25)
    n = 1 if with_pedestrian else 0
    agents = Agents(
        instance_tokens=np.array(["ped"][:n], dtype=object),
        categories=np.array(["human.pedestrian.adult"][:n], dtype=object),
        xy=np.array([[0.0, 22.0]][:n]).reshape(n, 2), yaw=np.zeros(n),
        size=np.array([[0.6, 0.6, 1.7]][:n]).reshape(n, 3), speed=np.full(n, 1.2),
        velocity_xy=np.array([[1.2, 0.0]][:n]).reshape(n, 2),
        boxes=np.array([shapely.box(-0.3, 21.7, 0.3, 22.3)][:n], dtype=object),
        history_xy=np.full((n, 3, 2), np.nan), is_vehicle=np.zeros(n, bool),
        is_pedestrian=np.ones(n, bool), is_cyclist=np.zeros(n, bool), is_static=np.zeros(n, bool),
        is_stationary=np.zeros(n, bool),
    )
    agent = TargetAgent("inst", "samp", "vehicle.car", np.array([0.0, 0.0]), math.pi / 2,
                        np.array([2.0, 4.5, 1.6]), 5.0, 0.0, 0.0, box)
    return RuleContext("boston-seaport", False, tiny_map(), agent, agents,
                       np.arange(1, 13) * 0.5, local, glob, paths, fps)
