"""Path primitives and connectors reproduce exactly through the devkit's arcline code."""

from __future__ import annotations

import math

import numpy as np
import pytest
from nuscenes.map_expansion.arcline_path_utils import discretize_lane, length_of_lane

from pipeline.world.geometry import Path, Prim, connector, wrap


def test_arclines_match_the_devkit_discretisation():
    p = Path((100.0, 120.0, 0.3), [Prim(0.0, 20.0), Prim(1 / 30, 15.0), Prim(-1 / 50, 10.0)])
    poses = discretize_lane(p.arclines(), 0.5)
    ex, ey, eyaw = p.end
    assert math.hypot(poses[-1][0] - ex, poses[-1][1] - ey) < 1e-3
    assert abs(wrap(poses[-1][2] - eyaw)) < 1e-6
    assert length_of_lane(p.arclines()) == pytest.approx(45.0)


@pytest.mark.parametrize(
    "goal",
    [
        (20.0, 15.0, math.pi / 2),
        (18.0, -12.0, -math.pi / 2),
        (30.0, 3.5, 0.0),
        (25.0, 10.0, math.radians(72)),
    ],
)
def test_connector_reaches_the_goal_pose_without_loops(goal):
    c = connector((0.0, 0.0, 0.0), goal)
    poses = discretize_lane(c.arclines(), 0.25)
    assert math.hypot(poses[-1][0] - goal[0], poses[-1][1] - goal[1]) < 1e-3
    assert abs(wrap(poses[-1][2] - goal[2])) < 1e-5
    turn = sum(abs(p.curvature) * p.length for p in c.prims)
    assert turn <= abs(wrap(goal[2])) + 0.9  # no full circles


def test_offset_and_reverse():
    p = Path((0.0, 0.0, 0.0), [Prim(0.0, 10.0), Prim(1 / 20, 20 * math.pi / 2)])
    left = p.offset(2.0)  # inner side of the left turn: radius 18
    assert left.prims[1].curvature == pytest.approx(1 / 18)
    ex, ey, _ = left.end
    assert (ex, ey) == pytest.approx((10 + 18, 20 - 2 + 0.0), abs=1e-9) or np.allclose(
        (ex, ey), (28.0, 20.0)
    )
    r = p.reversed()
    assert np.allclose(r.end[:2], p.start[:2]) and abs(wrap(r.end[2] - math.pi)) < 1e-9
