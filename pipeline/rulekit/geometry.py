"""Small vectorised geometry helpers shared by the context builder and the rules.

Conventions: points arrays are ``[K, N, 2]`` (K anchors × N poses, global frame, metres); the
path arrays the rules use have N = T + 1 (the agent's current position prepended to the T anchor
points), so pose index ``i`` is at time ``0.5 * i`` s. Nothing here loops over anchors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely

from pipeline.rulekit.api import MapIndex

#: A pose step shorter than this (m) carries the previous heading (a stationary anchor keeps
#: pointing where the agent points).
MIN_STEP_M: float = 0.05


# ------------------------------------------------------------------------------------ frames


def local_to_global(local: np.ndarray, xy: np.ndarray, yaw: float) -> np.ndarray:
    """Agent frame → global, for ``local`` of shape [..., 2].

    The devkit's ``convert_local_coords_to_global`` rotates by ``-angle_of_rotation(yaw)`` =
    ``yaw - pi/2``: the agent's +y axis maps to its heading ``(cos yaw, sin yaw)`` and +x to its
    right ``(sin yaw, -cos yaw)``. Here as one rotation matrix applied to the whole array.
    """
    a = yaw - math.pi / 2
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    return np.asarray(local, dtype=float) @ rot.T + np.asarray(xy, dtype=float)[:2]


def global_to_local(pts: np.ndarray, xy: np.ndarray, yaw: float) -> np.ndarray:
    """Inverse of :func:`local_to_global`."""
    a = yaw - math.pi / 2
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    return (np.asarray(pts, dtype=float) - np.asarray(xy, dtype=float)[:2]) @ rot


def unit(yaw) -> np.ndarray:
    """[..., 2] unit vectors of headings ``yaw``."""
    yaw = np.asarray(yaw, dtype=float)
    return np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)


# ------------------------------------------------------------------------------------ paths


def with_origin(points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """[K, T, 2] → [K, T+1, 2] with ``origin`` [2] prepended to every row."""
    points = np.asarray(points, dtype=float)
    o = np.broadcast_to(np.asarray(origin, dtype=float)[:2], (points.shape[0], 1, 2))
    return np.concatenate([o, points], axis=1)


def point_headings(points: np.ndarray, initial_yaw: float, min_step: float = MIN_STEP_M) -> np.ndarray:
    """[K, N] heading at each pose: pose 0 has ``initial_yaw``; pose i the heading of the step
    arriving at it (i-1 → i), or the last heading of a step longer than ``min_step`` (so standing
    still keeps the heading)."""
    d = np.diff(points, axis=1)  # [K, N-1, 2]
    ang = np.arctan2(d[..., 1], d[..., 0])
    valid = np.hypot(d[..., 0], d[..., 1]) >= min_step
    k, n1 = valid.shape
    idx = np.where(valid, np.arange(n1)[None, :], -1)
    idx = np.maximum.accumulate(idx, axis=1)
    seg = np.where(idx >= 0, np.take_along_axis(ang, np.maximum(idx, 0), axis=1), initial_yaw)
    return np.concatenate([np.full((k, 1), float(initial_yaw)), seg], axis=1)


def step_speeds(points: np.ndarray, dt: float = 0.5) -> np.ndarray:
    """[K, N-1] average speed (m/s) of each step."""
    d = np.diff(points, axis=1)
    return np.hypot(d[..., 0], d[..., 1]) / dt


def offset_along_heading(points: np.ndarray, headings: np.ndarray, distance: float) -> np.ndarray:
    """Points moved ``distance`` along their headings, e.g. the front bumper (L/2)."""
    return points + distance * unit(headings)


def linestrings(points: np.ndarray) -> np.ndarray:
    """[K, N, 2] → [K] shapely LineStrings (one C call)."""
    return shapely.linestrings(np.ascontiguousarray(points, dtype=float))


def swept_footprints(points: np.ndarray, headings: np.ndarray, length: float, width: float) -> np.ndarray:
    """[K] polygons swept by a ``length`` × ``width`` box whose centre follows each path.

    Construction (vectorised over K): the centre path is extended by ``length/2`` backwards from
    the first pose and forwards from the last pose along their headings (so the current box and
    the final box are inside), and offset by ``±width/2`` along each vertex's bisector normal; the
    left and right offset polylines form one ribbon polygon per anchor (one
    ``shapely.polygons`` call, ~1 ms for K = 415). Where a ribbon is invalid (its inner side
    folds on a tight turn at low speed or a reversal) the ``buffer(width/2)`` of the
    extended path with flat caps and round joins is used instead (~30 µs each). The anchor is
    read as a polyline through its 0.5 s poses, so on curves the ribbon follows the chords: a box
    tangent to the true arc sticks out by up to (step turn angle) × L/4 at its corners (0.14 m
    for a car at 8 m/s on a 32 m radius), and the rear/front swing of long vehicles on tight
    turns (off-tracking) is not modelled; tolerances in the rules absorb this. A path that
    reverses loses the box's overhang at the turning point. Union-of-boxes at the 13 poses was
    rejected: at speed, consecutive 0.5 s boxes leave gaps.
    """
    seg_h = np.concatenate([headings, headings[:, -1:]], axis=1)  # [K, N+1] segment headings
    u = unit(seg_h)
    back = points[:, :1] - 0.5 * length * u[:, :1]
    front = points[:, -1:] + 0.5 * length * u[:, -1:]
    ext = np.concatenate([back, points, front], axis=1)  # [K, N+2, 2]
    v = np.concatenate([u[:, :1], u[:, :-1] + u[:, 1:], u[:, -1:]], axis=1)
    v /= np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)
    left = np.stack([-v[..., 1], v[..., 0]], axis=-1) * (0.5 * width)
    ring = np.concatenate([ext + left, (ext - left)[:, ::-1]], axis=1)
    out = shapely.polygons(ring)
    # Validity without a GEOS call per ribbon: a ribbon can only be invalid where a side folds
    # back (an offset edge runs against its centre segment) or where the path turns by more than
    # ~pi in total (it may overlap itself), ...
    seg = np.diff(ext, axis=1)
    fold = ((np.diff(ext + left, axis=1) * seg).sum(-1) < 0) | ((np.diff(ext - left, axis=1) * seg).sum(-1) < 0)
    # ... or where a (sub-MIN_STEP) step runs across the carried heading; only those few are
    # checked with is_valid.
    seg_len = np.hypot(seg[..., 0], seg[..., 1])
    across = (seg * u).sum(-1) < 0.5 * seg_len
    turn = np.abs(np.angle(np.exp(1j * np.diff(seg_h, axis=1)))).sum(axis=1)
    suspect = fold.any(axis=1) | across.any(axis=1) | (turn > 2.5)
    bad = np.zeros(len(out), dtype=bool)
    bad[suspect] = ~shapely.is_valid(out[suspect])
    if bad.any():
        lines = shapely.remove_repeated_points(linestrings(ext[bad]), 1e-6)
        out[bad] = shapely.buffer(lines, 0.5 * width, cap_style="flat", join_style="round", quad_segs=4)
    return out


def step_box_corners(points: np.ndarray, headings: np.ndarray, length: float, width: float) -> np.ndarray:
    """[K, N-1, 4, 2] corners of the area a ``length`` × ``width`` box covers during each step
    (pose i-1 → i) of each path: one rectangle from the rear of the box at pose i-1 to its front
    at pose i, oriented along the step (``headings[:, i]``, which carries the previous heading
    over sub-``MIN_STEP_M`` steps). Plain numpy; :func:`step_boxes` makes them polygons.

    Used where *when* a box is somewhere matters (e.g. entering a crossing while it is
    occupied); :func:`swept_footprints` covers the whole path at once (a ribbon, with the
    approximations its docstring lists). On curves the rectangle follows the chord, like the
    footprints.
    """
    p0, p1 = points[:, :-1], points[:, 1:]
    u = unit(headings[:, 1:])
    n = np.stack([-u[..., 1], u[..., 0]], axis=-1) * (0.5 * width)
    back, front = p0 - 0.5 * length * u, p1 + 0.5 * length * u
    return np.stack([back + n, front + n, front - n, back - n], axis=-2)


def step_boxes(points: np.ndarray, headings: np.ndarray, length: float, width: float) -> np.ndarray:
    """[K, N-1] polygons of :func:`step_box_corners` (one ``shapely.polygons`` call)."""
    return shapely.polygons(step_box_corners(points, headings, length, width))


def any_polygon_intersects(geom, corners: np.ndarray) -> np.ndarray:
    """[K] bool: does any of the polygons ``corners`` [K, S, V, 2] of row k intersect ``geom``.

    Equal to ``shapely.intersects(geom, shapely.polygons(corners)).any(axis=1)``, but only the
    polygons whose bounding box meets ``geom``'s become shapely objects: creating the K × S
    polygons is what costs (~2 µs each; 5k per sample for K = 415 step boxes), and a crossing or
    a junction is reached by few of them. Bounding-box overlap is necessary for intersection, so
    the answer is exact.
    """
    corners = np.asarray(corners, dtype=float)
    k, s = corners.shape[:2]
    hit = np.zeros((k, s), dtype=bool)
    if k == 0 or s == 0 or shapely.is_empty(geom):
        return np.zeros(k, dtype=bool)
    x0, y0, x1, y1 = shapely.bounds(geom)
    # [K, S, 2] box bounds; elementwise over the V corners (numpy's min/max reduce over the
    # length-4 axis took 2.2 ms here against 0.36 ms for K = 415 x 10 steps).
    lo, hi = corners[:, :, 0].copy(), corners[:, :, 0].copy()
    for v in range(1, corners.shape[2]):
        np.minimum(lo, corners[:, :, v], out=lo)
        np.maximum(hi, corners[:, :, v], out=hi)
    near = (lo[..., 0] <= x1) & (hi[..., 0] >= x0) & (lo[..., 1] <= y1) & (hi[..., 1] >= y0)
    if near.any():
        shapely.prepare(geom)
        hit[near] = shapely.intersects(geom, shapely.polygons(corners[near]))
    return hit.any(axis=1)


def box_polygons(xy: np.ndarray, yaw: np.ndarray, size: np.ndarray) -> np.ndarray:
    """[N] box footprints from centres [N, 2], headings [N] and nuScenes sizes [N, 3] (w, l, h)."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    yaw = np.asarray(yaw, dtype=float).reshape(-1)
    size = np.asarray(size, dtype=float).reshape(-1, 3)
    f = unit(yaw) * (size[:, 1:2] / 2)  # forward half-length
    r = np.stack([np.sin(yaw), -np.cos(yaw)], axis=-1) * (size[:, 0:1] / 2)  # right half-width
    corners = np.stack([xy + f + r, xy + f - r, xy - f - r, xy - f + r], axis=1)
    if len(xy) == 0:
        return np.empty(0, dtype=object)
    return shapely.polygons(corners)


# ------------------------------------------------------------------------------------ tests


def first_true(mask: np.ndarray) -> np.ndarray:
    """[K, N] bool → [K] index of the first True per row, -1 when none."""
    mask = np.asarray(mask, dtype=bool)
    first = np.argmax(mask, axis=1)
    return np.where(mask.any(axis=1), first, -1)


def points_in(geom, points: np.ndarray) -> np.ndarray:
    """[K, N] bool: is each point inside (or on the boundary of) ``geom``."""
    shapely.prepare(geom)
    return shapely.intersects_xy(geom, points[..., 0], points[..., 1])


def first_entry_index(points: np.ndarray, geom) -> np.ndarray:
    """[K] first pose index whose *step arriving at it* touches ``geom`` (-1: never).

    Steps, not only poses, are tested, so a fast path that jumps over a thin polygon between
    two samples is still caught. Index 0 means the current pose is already inside.
    """
    k, n, _ = points.shape
    inside0 = points_in(geom, points[:, :1])[:, 0]
    segs = shapely.linestrings(np.stack([points[:, :-1], points[:, 1:]], axis=2).reshape(-1, 2, 2))
    shapely.prepare(geom)
    hit = shapely.intersects(geom, segs).reshape(k, n - 1)
    idx = first_true(hit)
    return np.where(inside0, 0, np.where(idx >= 0, idx + 1, -1))


def forward_crossing_index(points: np.ndarray, a: np.ndarray, direction: np.ndarray,
                           half_width: float, lateral_margin: float = 0.5) -> np.ndarray:
    """[K] first pose index ``i`` such that the step (i-1 → i) crosses, *forwards*, the line through
    ``a`` [2] perpendicular to ``direction`` [2] (unit), within ``half_width + lateral_margin`` of
    ``a`` laterally; -1 when no step does. Pure numpy (segment-line test)."""
    d = np.asarray(direction, dtype=float)
    n = np.array([-d[1], d[0]])
    rel = points - np.asarray(a, dtype=float)
    s = rel @ d  # along-track, > 0 beyond the line
    lat = rel @ n
    s0, s1 = s[:, :-1], s[:, 1:]
    crosses = (s0 <= 0) & (s1 > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(crosses, s0 / (s0 - s1), 0.0)
    lat_at = lat[:, :-1] + frac * (lat[:, 1:] - lat[:, :-1])
    hit = crosses & (np.abs(lat_at) <= half_width + lateral_margin)
    idx = first_true(hit)
    return np.where(idx >= 0, idx + 1, -1)


# ------------------------------------------------------------------------------------ stop lines


@dataclass(frozen=True)
class StopLineFrames:
    """Per-stop-line frames of a map (arrays of length S = number of stop lines).

    ``direction`` is the unit travel direction through the line; ``centre`` the polygon centroid;
    ``entry``/``exit`` the along-track offsets (≤ 0 ≤) of the polygon's near and far edges from
    the centre; ``half_width`` its lateral half-extent; ``junction`` the index (into the
    ``road_segment`` layer) of the intersection the line leads into, -1 when none is within
    ``JUNCTION_SEARCH_M``; ``direction_source`` says how the direction was found (``"lane"``:
    from the map's lane arclines, ``"record"``: an explicit ``_approach_yaw``, ``"junction"``:
    towards the junction, ``"axis"``: the polygon's short axis, sign unknown).
    """

    types: np.ndarray
    centre: np.ndarray
    direction: np.ndarray
    entry: np.ndarray
    exit: np.ndarray
    half_width: np.ndarray
    junction: np.ndarray
    direction_source: np.ndarray

    def exit_point(self, j: int) -> np.ndarray:
        return self.centre[j] + self.exit[j] * self.direction[j]

    def entry_point(self, j: int) -> np.ndarray:
        return self.centre[j] + self.entry[j] * self.direction[j]

    def along(self, j: int, pts: np.ndarray) -> np.ndarray:
        """Along-track coordinate of ``pts`` [..., 2] relative to the line's far (exit) edge."""
        return (pts - self.exit_point(j)) @ self.direction[j]

    def lateral(self, j: int, pts: np.ndarray) -> np.ndarray:
        d = self.direction[j]
        return (pts - self.centre[j]) @ np.array([-d[1], d[0]])


JUNCTION_SEARCH_M: float = 15.0


def junction_indices(map_index: MapIndex) -> np.ndarray:
    """Indices of the ``road_segment`` records with ``is_intersection`` true."""
    if "road_segment" not in map_index or len(map_index["road_segment"]) == 0:
        return np.zeros(0, dtype=int)
    flags = map_index["road_segment"].field("is_intersection")
    return np.flatnonzero([bool(f) for f in flags])


def stop_line_frames(map_index: MapIndex) -> StopLineFrames:
    """The :class:`StopLineFrames` of a map, computed once and cached in ``map_index.derived``."""
    cached = map_index.derived.get("stop_line_frames")
    if cached is not None:
        return cached
    layer = map_index.layers.get("stop_line")
    n = 0 if layer is None else len(layer)
    types = np.array([r.get("stop_line_type") for r in layer.records] if n else [], dtype=object)
    centre = np.zeros((n, 2))
    direction = np.zeros((n, 2))
    entry, exit_, half = np.zeros(n), np.zeros(n), np.zeros(n)
    junction = np.full(n, -1, dtype=int)
    source = np.empty(n, dtype=object)
    jidx = junction_indices(map_index)
    jgeoms = map_index["road_segment"].geoms[jidx] if len(jidx) else np.empty(0, dtype=object)
    for j in range(n):  # S is small (tens to a few hundred per map); done once per map
        poly = layer.geoms[j]
        c = np.array(poly.centroid.coords[0])
        centre[j] = c
        rec = layer.records[j]
        rect = np.array(shapely.minimum_rotated_rectangle(poly).exterior.coords)[:4]
        e1, e2 = rect[1] - rect[0], rect[2] - rect[1]
        short = e1 if np.linalg.norm(e1) <= np.linalg.norm(e2) else e2
        short = short / max(np.linalg.norm(short), 1e-9)
        dist = shapely.distance(jgeoms, shapely.Point(c)) if len(jgeoms) else np.zeros(0)
        near_j = int(np.argmin(dist)) if len(dist) and dist.min() <= JUNCTION_SEARCH_M else -1
        if rec.get("_approach_yaw") is not None:
            d = unit(float(rec["_approach_yaw"]))
            source[j] = rec.get("_approach_source", "record")
        elif near_j >= 0:
            to_j = np.array(jgeoms[near_j].centroid.coords[0]) - c
            # The axis of the line's rectangle most aligned with the way to the junction.
            long_ = np.array([-short[1], short[0]])
            axis = short if abs(to_j @ short) >= abs(to_j @ long_) else long_
            d = axis * (1.0 if to_j @ axis >= 0 else -1.0)
            source[j] = "junction"
        else:
            d = short
            source[j] = "axis"
        direction[j] = d
        ring = np.array(poly.exterior.coords) - c
        s = ring @ d
        lat = ring @ np.array([-d[1], d[0]])
        entry[j], exit_[j], half[j] = s.min(), s.max(), np.abs(lat).max()
        if near_j >= 0:
            junction[j] = int(jidx[near_j])
    frames = StopLineFrames(types, centre, direction, entry, exit_, half, junction, source)
    map_index.derived["stop_line_frames"] = frames
    return frames


def approach_mask(frames: StopLineFrames, j: int, xy: np.ndarray, yaw: np.ndarray,
                  reach_m: float, heading_cos: float = 0.7, lateral_margin: float = 1.0,
                  front_offset: np.ndarray | float = 0.0, past_m: float = 0.0) -> np.ndarray:
    """[N] bool: agents at ``xy`` [N,2] heading ``yaw`` [N] are on stop line ``j``'s approach:
    travelling with the line's direction (cos ≥ ``heading_cos``), laterally within the line's
    extent + ``lateral_margin``, with their front (centre + ``front_offset`` along the heading)
    between ``reach_m`` before the line's near edge and ``past_m`` beyond its far edge."""
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    yaw = np.asarray(yaw, dtype=float).reshape(-1)
    front = xy + np.asarray(front_offset, dtype=float).reshape(-1, 1) * unit(yaw)
    s = frames.along(j, front)
    depth = frames.exit[j] - frames.entry[j]
    lat = np.abs(frames.lateral(j, front))
    aligned = unit(yaw) @ frames.direction[j] >= heading_cos
    return aligned & (lat <= frames.half_width[j] + lateral_margin) & (s >= -(reach_m + depth)) & (s <= past_m)


def envelope(points: np.ndarray, margin: float = 0.0):
    """Axis-aligned box (shapely Polygon) around all points [..., 2], grown by ``margin``."""
    p = np.asarray(points, dtype=float)
    x, y = p[..., 0], p[..., 1]  # per-coordinate reductions: ~20x faster than axis=0 on [n, 2]
    return shapely.box(x.min() - margin, y.min() - margin, x.max() + margin, y.max() + margin)


def candidate_stop_lines(map_index: MapIndex, region, types: tuple[str, ...]) -> np.ndarray:
    """Indices of stop lines of the given ``types`` that intersect ``region``."""
    if "stop_line" not in map_index or len(map_index["stop_line"]) == 0:
        return np.zeros(0, dtype=int)
    idx = np.sort(map_index.query("stop_line", region))
    frames = stop_line_frames(map_index)
    return idx[np.isin(frames.types[idx], types)]


# ------------------------------------------------------------------------------------ context


def path_points(ctx) -> np.ndarray:
    """[K, T+1, 2] the agent's current position followed by the T global anchor points."""
    pts = ctx.extras.get("path_points")
    return pts if pts is not None else with_origin(ctx.anchors_global, ctx.agent.xy)


def path_headings(ctx) -> np.ndarray:
    """[K, T+1] heading at each pose of :func:`path_points` (see :func:`point_headings`)."""
    hd = ctx.extras.get("path_headings")
    return hd if hd is not None else point_headings(path_points(ctx), ctx.agent.yaw)


def front_points(ctx) -> np.ndarray:
    """[K, T+1, 2] the front-bumper centre of the agent's box along each path."""
    return offset_along_heading(path_points(ctx), path_headings(ctx), 0.5 * float(ctx.agent.size[1]))


def pose_times(ctx) -> np.ndarray:
    """[T+1] time (s) of each pose of :func:`path_points` (0 = now)."""
    return np.concatenate([[0.0], np.asarray(ctx.times, dtype=float)])
