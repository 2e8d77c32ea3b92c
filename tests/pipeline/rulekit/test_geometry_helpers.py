"""Vectorised geometry helpers the rules share: the bounding-box-filtered intersection test must
give exactly the brute-force answer, and the step boxes are the rectangles the docstring states."""

import numpy as np
import pytest
import shapely

from pipeline.rulekit import geometry as geo


def test_step_box_of_a_straight_step_spans_rear_to_front():
    # One path along +x: pose 0 at x=0, pose 1 at x=5; a 4 m x 2 m box.
    pts = np.array([[[0.0, 0.0], [5.0, 0.0]]])
    head = np.zeros((1, 2))
    box = geo.step_boxes(pts, head, length=4.0, width=2.0)[0, 0]
    assert shapely.bounds(box).tolist() == pytest.approx([-2.0, -1.0, 7.0, 1.0])
    assert box.area == pytest.approx(9.0 * 2.0)


@pytest.mark.parametrize("seed", range(5))
def test_any_polygon_intersects_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    k, n = 60, 13
    start = rng.uniform(-20, 20, size=(k, 1, 2))
    pts = start + np.cumsum(rng.normal(0.0, 2.0, size=(k, n, 2)), axis=1)
    head = geo.point_headings(pts, 0.0)
    corners = geo.step_box_corners(pts, head, 4.5, 1.9)
    crossing = shapely.Polygon([(-3, -8), (3, -8), (4, 8), (-2, 8)])  # a skewed crossing
    steps = rng.random(n - 1) < 0.6
    fast = geo.any_polygon_intersects(crossing, corners[:, steps])
    slow = shapely.intersects(crossing, geo.step_boxes(pts, head, 4.5, 1.9)[:, steps]).any(axis=1)
    assert fast.dtype == bool and fast.shape == (k,)
    np.testing.assert_array_equal(fast, slow)
    assert 0 < fast.sum() < k  # the case is not trivial either way


def test_any_polygon_intersects_bbox_overlap_alone_is_not_a_hit():
    # A unit square whose bounding box overlaps a triangle's, but the shapes stay apart.
    tri = shapely.Polygon([(0, 0), (4, 0), (0, 4)])
    square = np.array([[[[3.2, 3.2], [4.2, 3.2], [4.2, 4.2], [3.2, 4.2]]]])
    touching = np.array([[[[2.0, 2.0], [3.0, 2.0], [3.0, 3.0], [2.0, 3.0]]]])  # corner on the hypotenuse
    assert geo.any_polygon_intersects(tri, square).tolist() == [False]
    assert geo.any_polygon_intersects(tri, touching).tolist() == [True]


def test_any_polygon_intersects_with_no_steps_or_empty_geometry_is_all_false():
    corners = np.zeros((3, 0, 4, 2))
    assert geo.any_polygon_intersects(shapely.box(0, 0, 1, 1), corners).tolist() == [False] * 3
    one = np.array([[[[0, 0], [1, 0], [1, 1], [0, 1]]]], dtype=float)
    assert geo.any_polygon_intersects(shapely.Polygon(), one).tolist() == [False]
