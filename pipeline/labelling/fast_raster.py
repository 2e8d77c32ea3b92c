"""A fast re-implementation of the devkit's agent-centric BEV raster, pixel for pixel.

The devkit's ``InputRepresentation(StaticLayerRasterizer, AgentBoxesWithFadedHistory, Rasterizer)``
spends 40-100 ms per sample (cpu preset, memoised map queries) in Python: a linear scan over every map record per layer per sample,
shapely affinity calls per polygon, ``colorsys`` plus one ``cv2.line`` per 1 m lane segment and
one ``cv2.boxPoints`` per agent box. This module draws the *same* picture with the same OpenCV
primitives on the same canvases, but

- selects the map records of all layers with one STRtree query (built once per map and process)
  and clips them with one vectorised ``shapely.intersection`` call,
- applies the devkit's affine chain (rotate, translate, translate, scale; shapely's own
  element-wise formula) to all vertices at once,
- caches the 1 m lane discretisations per lane, colours all segments at once (the devkit's
  ``angle_diff`` + ``colorsys.hsv_to_rgb``, vectorised with the same float operations) and draws
  each run of equally coloured consecutive segments with one ``cv2.polylines`` (identical to the
  per-segment ``cv2.line`` calls: OpenCV draws a thick polyline segment by segment),
- computes all box corners at once (``cv2.boxPoints``' float32 formula, vectorised),
- skips strokes and boxes that cannot reach the crop (they change no output pixel),
- warps only the rows and columns that the crop keeps (``warpAffine`` computes each output pixel
  from its absolute position, so a smaller ``dsize`` gives the same pixels; tested),
- composites with ``cv2.LUT`` / ``cv2.copyTo`` under the devkit's own foreground mask.

Why not one global image per map warped per sample: the devkit draws lanes and agents on an
agent-anchored grid and *then* rotates them bilinearly, so a map-anchored image differs at every
edge (a lane is 7 px wide at every preset, 10.5 m at the test preset); and a global image of a real
nuScenes map at the paper's 0.1 m/px is ~3 x 10^4 px on a side (~2.7 GB).

Per-process caches: per map its ``MapGeometry`` (STRtrees, lane discretisations on first use), per
annotation its pose, per sample (LRU, 256) its boxes, since several prediction agents share one.

What draws exactly like the devkit (see ``tests/pipeline/labelling/test_fast_raster.py`` for the
measured agreement): the layers ``drivable_area`` (white), ``ped_crossing`` (slate grey 119, 136,
153), ``walkway`` (blue) in that order, each record's exteriors filled, then its holes cleared,
as the devkit's ``mask_for_polygons`` does (so a later record's hole erases an earlier record); lanes and lane connectors within a 50 m box,
discretised at 1 m, cv2 thickness 5 (7 px wide), hue = heading relative to the agent (same
direction = hue 180 deg, cyan; opposite = red);
agent boxes (vehicles yellow, objects violet, humans/animals orange, the target red) with
``history_s`` of history faded to HSV value 0.4; the combination by the devkit's "non-black
foreground overwrites" rule. The geometry (work canvas ``2 * max(extent)`` metres, rotation about
its centre, crop rows ``[0, (ahead + behind) / res)``) is the devkit's (raster.py docstring).
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import shapely
import shapely.affinity

from pipeline.labelling.raster_config import RasterConfig

#: StaticLayerRasterizer's defaults (the test checks they still are).
LAYER_NAMES: tuple[str, ...] = ("drivable_area", "ped_crossing", "walkway")
LAYER_COLORS: tuple[tuple[int, int, int], ...] = ((255, 255, 255), (119, 136, 153), (0, 0, 255))
#: draw_lanes_in_agent_frame's constants: query radius (m), discretisation (m), cv2 thickness
#: (OpenCV paints thickness 5 as a 7 px wide stroke with round caps).
LANE_RADIUS_M = 50.0
LANE_STEP_M = 1.0
LANE_THICKNESS_PX = 5
TARGET_COLOR = (255.0, 0.0, 0.0)


# --------------------------------------------------------------------------------------------
# Map geometry, indexed once per map and process


class MapGeometry:
    """The polygon layers and lanes of one map as the raster needs them, with STRtrees.

    ``polygons`` holds every polygon of the three layers in the devkit's drawing order (layer by
    layer, record by record), ``layer_of`` its layer (index into ``colors``); ``lane_polygons[i]``
    decides whether lane ``i`` is near the agent (``get_records_in_radius`` intersects the lane
    polygon with a square) and ``lane_poses(i)`` is its centreline at 1 m, float64 [n, 3]
    (x, y, yaw), discretised on first use.
    """

    def __init__(self, layers: Sequence[Sequence], lane_polygons: Sequence, lane_poses_fn: Callable[[int], object],
                 colors: Sequence[tuple[int, int, int]] = LAYER_COLORS) -> None:
        if len(layers) != len(colors):
            raise ValueError(f"{len(layers)} polygon layers but {len(colors)} colours")
        self.colors = [tuple(c) for c in colors]
        self.polygons = np.array([p for layer in layers for p in layer], dtype=object)
        self.layer_of = np.repeat(np.arange(len(layers)), [len(layer) for layer in layers])
        self.tree = shapely.STRtree(self.polygons)
        self.lane_polygons = np.array(list(lane_polygons), dtype=object)
        self.lane_tree = shapely.STRtree(self.lane_polygons)
        self._lane_poses_fn = lane_poses_fn
        self._lane_poses: dict[int, np.ndarray] = {}

    def lane_poses(self, i: int) -> np.ndarray:
        poses = self._lane_poses.get(i)
        if poses is None:
            poses = np.asarray(self._lane_poses_fn(i), dtype=np.float64).reshape(-1, 3)
            self._lane_poses[i] = poses
        return poses

    @classmethod
    def from_nusc_map(cls, nusc_map) -> MapGeometry:
        """Read a devkit ``NuScenesMap`` the way StaticLayerRasterizer and get_lanes_in_radius do:
        drivable areas record by record and polygon by polygon (all of them), the other layers one
        polygon per record and only the valid ones; lanes, then lane connectors."""
        from nuscenes.map_expansion.arcline_path_utils import discretize_lane

        layers = []
        for name in LAYER_NAMES:
            if name == "drivable_area":
                polys = [nusc_map.extract_polygon(t) for rec in nusc_map.drivable_area for t in rec["polygon_tokens"]]
            else:
                polys = [nusc_map.extract_polygon(rec["polygon_token"]) for rec in getattr(nusc_map, name)]
                polys = [p for p in polys if p.is_valid]
            layers.append(polys)
        lane_recs = list(nusc_map.lane) + list(nusc_map.lane_connector)
        tokens = [r["token"] for r in lane_recs]

        def poses(i: int):
            return discretize_lane(nusc_map.arcline_path_3.get(tokens[i], []), LANE_STEP_M)

        return cls(layers, [nusc_map.extract_polygon(r["polygon_token"]) for r in lane_recs], poses)


# --------------------------------------------------------------------------------------------
# The devkit's scalar helpers, vectorised with the same float operations


def correct_yaw(yaw: float) -> float:
    """static_layers.correct_yaw."""
    return -math.pi - yaw if yaw <= 0 else math.pi - yaw


def angle_of_rotation(yaw: float) -> float:
    """helper.angle_of_rotation: the rotation that brings ``yaw`` onto +y."""
    return (np.pi / 2) + np.sign(-yaw) * np.abs(yaw)


def lane_colors(agent_yaw: float, lane_yaw: np.ndarray) -> np.ndarray:
    """static_layers.color_by_yaw for many lane yaws: float64 [n, 3] RGB in 0..255.

    angle_diff(agent, lane, 2 pi) + pi as hue (same direction -> pi -> hue 180 deg, cyan), then
    colorsys.hsv_to_rgb(h, 1, 1) * 255, operation for operation."""
    period = 2 * np.pi
    diff = np.remainder(agent_yaw - lane_yaw + period / 2, period) - period / 2
    diff = np.where(diff > np.pi, diff - 2 * np.pi, diff)
    angle = diff + np.pi
    angle = angle * 180 / np.pi
    h = angle / 360
    i = np.trunc(h * 6.0)
    f = (h * 6.0) - i
    q = 1.0 * (1.0 - 1.0 * f)
    t = 1.0 * (1.0 - 1.0 * (1.0 - f))
    v = np.ones_like(h)
    p = np.zeros_like(h)
    sector = np.remainder(i.astype(np.int64), 6)
    r = np.choose(sector, [v, q, p, p, t, v])
    g = np.choose(sector, [t, v, v, q, p, p])
    b = np.choose(sector, [p, p, t, v, v, q])
    return np.stack([r, g, b], axis=1) * 255


def box_corners(cx: np.ndarray, cy: np.ndarray, length: np.ndarray, width: np.ndarray, angle_deg: np.ndarray) -> np.ndarray:
    """``cv2.boxPoints(((cx, cy), (length, width), angle_deg))`` for many boxes: float32 [n, 4, 2].

    OpenCV's RotatedRect::points in float32, term by term (the test checks bit equality)."""
    f = np.float32
    c, r, w, h = cx.astype(f), cy.astype(f), length.astype(f), width.astype(f)
    rad = angle_deg.astype(f).astype(np.float64) * np.pi / 180.0
    b = np.cos(rad).astype(f) * f(0.5)
    a = np.sin(rad).astype(f) * f(0.5)
    p0 = np.stack([c - a * h - b * w, r + b * h - a * w], -1)
    p1 = np.stack([c + a * h - b * w, r - b * h - a * w], -1)
    p2 = np.stack([f(2) * c - p0[:, 0], f(2) * r - p0[:, 1]], -1)
    p3 = np.stack([f(2) * c - p1[:, 0], f(2) * r - p1[:, 1]], -1)
    return np.stack([p0, p1, p2, p3], axis=1)


def _affine(xy: np.ndarray, a: float, b: float, d: float, e: float, xoff: float, yoff: float) -> np.ndarray:
    """shapely.affinity.affine_transform's element-wise formula (not a matmul: same bits)."""
    x, y = xy[:, 0], xy[:, 1]
    return np.stack([a * x + b * y + xoff, d * x + e * y + yoff], axis=1)


def overlay(base: np.ndarray, fg: np.ndarray) -> np.ndarray:
    """combinators.add_foreground_to_image, in place on ``base``: where ``fg`` is not black after
    BGR->gray (on RGB data, as the devkit does), ``fg`` replaces ``base``."""
    _, mask = cv2.threshold(cv2.cvtColor(fg, cv2.COLOR_BGR2GRAY), 0, 255, cv2.THRESH_BINARY)
    return cv2.copyTo(fg, mask, base)


# --------------------------------------------------------------------------------------------
# Agents


@dataclass
class AgentBoxes:
    """Every box to draw for one sample, in drawing order (later boxes overwrite earlier ones).

    xy: float64 [n, 2] global centre; yaw: float64 [n]; width, length: float64 [n] metres
    (nuScenes size[0], size[1]); color: float64 [n, 3] RGB after fading."""

    xy: np.ndarray
    yaw: np.ndarray
    width: np.ndarray
    length: np.ndarray
    color: np.ndarray

    @classmethod
    def empty(cls) -> AgentBoxes:
        z = np.zeros(0)
        return cls(np.zeros((0, 2)), z, z, z, np.zeros((0, 3)))


# --------------------------------------------------------------------------------------------
# The renderer


class RasterCanvas:
    """The devkit's canvas geometry for one config, and the drawing on it (no devkit needed)."""

    def __init__(self, cfg: RasterConfig) -> None:
        self.cfg = cfg
        res = cfg.resolution_m
        self.side_m = 2 * max(cfg.meters_ahead, cfg.meters_behind, cfg.meters_left, cfg.meters_right)
        self.side_px = int(self.side_m / res)
        # get_crops
        self.rows = slice(0, int((cfg.meters_ahead + cfg.meters_behind) / res))
        self.cols = slice(int(self.side_px / 2 - cfg.meters_left / res), int(self.side_px / 2 + cfg.meters_right / res))
        self.out_shape = (self.rows.stop - self.rows.start, self.cols.stop - self.cols.start, 3)

    # --- static layers -------------------------------------------------------------------

    def _rotation(self, yaw: float) -> np.ndarray:
        """get_rotation_matrix: rotate about the canvas centre so that ``yaw`` points up."""
        n = self.side_px
        return cv2.getRotationMatrix2D((n / 2, n / 2), angle_of_rotation(yaw) * 180 / np.pi, 1)

    def _polygon_masks(self, geom: MapGeometry, x: float, y: float, yaw: float) -> list[np.ndarray]:
        """NuScenesMapExplorer.get_map_mask for all layers: uint8 [side, side] each, y up, holding
        ``k + 1`` (not 1) where layer ``k`` is set, so that the layers combine by maximum."""
        side_m, n = self.side_m, self.side_px
        masks = [np.zeros((n, n), np.uint8) for _ in geom.colors]
        patch_angle = angle_of_rotation(correct_yaw(yaw)) * 180 / np.pi
        # get_patch_coord: the square patch rotated by patch_angle about the agent.
        patch = shapely.affinity.rotate(shapely.box(x - side_m / 2, y - side_m / 2, x + side_m / 2, y + side_m / 2),
                                        patch_angle, origin=(x, y), use_radians=False)
        # Only records that can reach the cropped part of the canvas (+2 px) are drawn at all.
        s = n / side_m
        lx0, lx1 = self.cols.start / s - side_m / 2, self.cols.stop / s - side_m / 2
        ly0, ly1 = (n - self.rows.stop) / s - side_m / 2, (n - self.rows.start) / s - side_m / 2
        m = 2 / s
        corners = np.array([[lx0 - m, ly0 - m], [lx1 + m, ly0 - m], [lx1 + m, ly1 + m], [lx0 - m, ly1 + m]])
        th = math.radians(patch_angle)
        rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
        reach = shapely.polygons(corners @ rot.T + [x, y])
        idx = np.sort(geom.tree.query(reach, predicate="intersects"))
        if idx.size == 0:
            return masks
        clipped = shapely.intersection(geom.polygons[idx], patch)
        # All rings of all records at once: polygon parts -> rings (exterior first) -> vertices.
        parts, rec_of_part = shapely.get_parts(clipped, return_index=True)
        keep = (shapely.get_type_id(parts) == 3) & ~shapely.is_empty(parts)  # a clip can leave lines
        parts, rec_of_part = parts[keep], rec_of_part[keep]
        if parts.size == 0:
            return masks
        rings, part_of_ring = shapely.get_rings(parts, return_index=True)
        is_hole = np.ones(len(rings), dtype=bool)
        is_hole[np.searchsorted(part_of_ring, np.arange(len(parts)))] = False
        xy, ring_of_pt = shapely.get_coordinates(rings, return_index=True)
        # The devkit's chain, vertex by vertex (same float ops): affinity.rotate(-patch_angle, origin
        # agent), translate(-agent), [clip to the local box: a no-op up to rounding noise, skipped],
        # translate(+side/2), scale(px per m, origin 0).
        ang = -patch_angle * math.pi / 180.0
        cosp, sinp = math.cos(ang), math.sin(ang)
        cosp = 0.0 if abs(cosp) < 2.5e-16 else cosp
        sinp = 0.0 if abs(sinp) < 2.5e-16 else sinp
        xy = _affine(xy, cosp, -sinp, sinp, cosp, x - x * cosp + y * sinp, y - x * sinp - y * cosp)
        xy = _affine(xy, 1.0, 0.0, 0.0, 1.0, -x, -y)
        xy = _affine(xy, 1.0, 0.0, 0.0, 1.0, side_m / 2.0, side_m / 2.0)
        xy = _affine(xy, n / side_m, 0.0, 0.0, n / side_m, 0.0, 0.0)
        pts = np.split(xy.round().astype(np.int32), np.flatnonzero(np.diff(ring_of_pt)) + 1)  # int_coords
        rec_of_ring = rec_of_part[part_of_ring]
        layer_of_rec = geom.layer_of[idx]
        # mask_for_polygons, one record at a time: all its exteriors set (one call), then holes 0.
        bounds = np.flatnonzero(np.diff(rec_of_ring)) + 1
        for lo, hi in zip(np.r_[0, bounds].tolist(), np.r_[bounds, len(rings)].tolist(), strict=True):
            k = int(layer_of_rec[rec_of_ring[lo]])
            mask = masks[k]
            cv2.fillPoly(mask, [pts[j] for j in range(lo, hi) if not is_hole[j]], k + 1)
            if is_hole[lo:hi].any():
                cv2.fillPoly(mask, [pts[j] for j in range(lo, hi) if is_hole[j]], 0)
        return masks

    def _reaches_crop(self, rot: np.ndarray, col: np.ndarray, row: np.ndarray, radius: np.ndarray) -> np.ndarray:
        """Whether a disc (centre ``col``, ``row`` on the unrotated canvas, ``radius`` px) can touch
        a pixel that the cropped warp reads: bool mask. What cannot changes nothing, so it need
        not be drawn. (Conservative: 2 px of slack for the bilinear taps and rounding.)"""
        u = rot[0, 0] * col + rot[0, 1] * row + rot[0, 2]
        v = rot[1, 0] * col + rot[1, 1] * row + rot[1, 2]
        m = radius + 2.0
        return (u >= self.cols.start - m) & (u <= self.cols.stop + m) & (v >= self.rows.start - m) & (v <= self.rows.stop + m)

    def _lanes(self, geom: MapGeometry, x: float, y: float, yaw: float, rot: np.ndarray) -> np.ndarray:
        """draw_lanes_in_agent_frame before its rotation: float64 [side, side, 3], north up."""
        n, res = self.side_px, self.cfg.resolution_m
        img = np.zeros((n, n, 3))
        r = LANE_RADIUS_M
        idx = np.sort(geom.lane_tree.query(shapely.box(x - r, y - r, x + r, y + r), predicate="intersects"))
        poses = [p for p in (geom.lane_poses(i) for i in idx) if len(p) >= 2]
        if not poses:
            return img
        centre = int(n / 2)
        # All lanes' segments at once; a segment joins pose j and j+1 of the same lane.
        allp = np.concatenate(poses)
        col = (centre + (allp[:, 0] - x) / res).astype(np.int64)  # convert_to_pixel_coords: int()
        row = (centre + (-(allp[:, 1] - y)) / res).astype(np.int64)
        pix = np.stack([col, row], axis=1).astype(np.int32)
        starts = np.ones(len(allp), dtype=bool)
        starts[np.cumsum([len(p) for p in poses]) - 1] = False  # a lane's last pose starts nothing
        seg = np.flatnonzero(starts)
        # Skip segments whose 7 px stroke cannot reach what the warp reads (they change nothing).
        dc, dr = (col[seg + 1] - col[seg]) / 2, (row[seg + 1] - row[seg]) / 2
        seg = seg[self._reaches_crop(rot, col[seg] + dc, row[seg] + dr, np.hypot(dc, dr) + LANE_THICKNESS_PX / 2 + 1)]
        if seg.size == 0:
            return img
        colors = lane_colors(yaw, allp[seg, 2])
        # Runs of consecutive segments with one colour -> one polyline each (the same strokes as
        # one cv2.line per segment); consecutive runs of one colour -> one polylines call.
        same_color = (colors[1:] == colors[:-1]).all(axis=1)
        new_run = np.r_[True, ~((seg[1:] == seg[:-1] + 1) & same_color)]
        run_starts = np.flatnonzero(new_run)
        run_ends = np.r_[run_starts[1:], len(seg)]  # exclusive, in segment indices
        new_call = np.r_[True, ~same_color[run_starts[1:] - 1]]
        firsts, lasts = seg[run_starts].tolist(), (seg[run_ends - 1] + 2).tolist()
        call_colors = iter(colors[run_starts[new_call]].tolist())
        curves: list[np.ndarray] = []
        color = None
        for a, b, call in zip(firsts, lasts, new_call.tolist(), strict=True):
            if call:
                if curves:
                    cv2.polylines(img, curves, False, color, thickness=LANE_THICKNESS_PX)
                curves, color = [], tuple(next(call_colors))
            curves.append(pix[a:b])
        cv2.polylines(img, curves, False, color, thickness=LANE_THICKNESS_PX)
        return img

    def _warp_crop(self, img: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """warpAffine (bilinear, float) + astype(uint8) + get_crops."""
        # Only the kept rows/columns: each output pixel depends on its absolute position only.
        warped = cv2.warpAffine(img, rot, (self.cols.stop, self.rows.stop))
        return warped.astype(np.uint8)[self.rows, self.cols]

    def static_layers(self, geom: MapGeometry, x: float, y: float, yaw: float, rot: np.ndarray | None = None) -> np.ndarray:
        """StaticLayerRasterizer.make_representation: uint8 [H, W, 3]."""
        rot = self._rotation(yaw) if rot is None else rot
        # The devkit flips each y-up mask to image rows (mask[::-1]) before cropping; every layer
        # colour is non-black, so a later layer overwrites the earlier ones: the top layer wins.
        top = np.zeros(self.out_shape[:2], np.uint8)
        for mask in self._polygon_masks(geom, x, y, yaw):
            np.maximum(top, mask[::-1][self.rows, self.cols], out=top)
        lut = np.zeros((1, 256, 3), np.uint8)
        lut[0, 1 : len(geom.colors) + 1] = geom.colors
        out = cv2.LUT(cv2.merge([top, top, top]), lut)
        lanes = self._warp_crop(self._lanes(geom, x, y, yaw, rot), rot)
        return overlay(out, lanes)

    # --- agents --------------------------------------------------------------------------

    def agents(self, boxes: AgentBoxes, x: float, y: float, yaw: float, rot: np.ndarray | None = None) -> np.ndarray:
        """AgentBoxesWithFadedHistory.make_representation: uint8 [H, W, 3]."""
        rot = self._rotation(yaw) if rot is None else rot
        n, res = self.side_px, self.cfg.resolution_m
        img = np.zeros((n, n, 3))
        if len(boxes.yaw):
            # convert_to_pixel_coords with the float centre (n/2, n/2), then int().
            row = (n / 2 + (-(boxes.xy[:, 1] - y)) / res).astype(np.int64)
            col = (n / 2 + (boxes.xy[:, 0] - x) / res).astype(np.int64)
            corners = box_corners(col.astype(np.float64), row.astype(np.float64), boxes.length / res, boxes.width / res,
                                  -boxes.yaw * 180 / np.pi)
            corners = corners.astype(np.intp)  # np.intp(box): truncation
            half_diag = np.hypot(boxes.length, boxes.width) / res / 2 + 1
            vis = self._reaches_crop(rot, col.astype(np.float64), row.astype(np.float64), half_diag)
            # One fillPoly per box: OpenCV fills several contours even-odd, the devkit one by one.
            for k in np.flatnonzero(vis).tolist():
                cv2.fillPoly(img, [corners[k]], tuple(boxes.color[k].tolist()))
        return self._warp_crop(img, rot)

    def render(self, geom: MapGeometry, x: float, y: float, yaw: float, boxes: AgentBoxes) -> np.ndarray:
        """The combined raster (Rasterizer.combine of static layers and agents): uint8 [H, W, 3]."""
        rot = self._rotation(yaw)
        out = self.static_layers(geom, x, y, yaw, rot)
        return overlay(out, self.agents(boxes, x, y, yaw, rot))


class FastRasterizer:
    """Drop-in for :class:`~pipeline.labelling.raster.DevkitRasterizer` (same ``render``)."""

    def __init__(self, helper, cfg: RasterConfig) -> None:
        self.helper = helper
        self.cfg = cfg
        self.canvas = RasterCanvas(cfg)
        if self.canvas.out_shape != cfg.shape:
            raise ValueError(f"raster canvas {self.canvas.out_shape} differs from the preset's {cfg.shape}")
        self._maps: dict[str, MapGeometry] = {}
        self._ann: dict[str, tuple] = {}  # annotation token -> (x, y, yaw, width, length, category)
        self._fades: dict[tuple, tuple] = {}
        # Several prediction agents share a sample: keep its boxes for the next few renders.
        self._tracks: OrderedDict[str, dict] = OrderedDict()
        self.track_cache_size = 256
        self._lock = threading.Lock()

    def map_geometry(self, map_name: str) -> MapGeometry:
        geom = self._maps.get(map_name)
        if geom is None:
            from pipeline.devkit import load_map

            nusc_map = load_map(self.helper.data.dataroot, map_name)
            geom = self._maps[map_name] = MapGeometry.from_nusc_map(nusc_map)
        return geom

    def _pose(self, ann: dict) -> tuple:
        rec = self._ann.get(ann["token"])
        if rec is None:
            from nuscenes.eval.common.utils import quaternion_yaw
            from pyquaternion import Quaternion

            x, y = ann["translation"][:2]
            rec = (x, y, quaternion_yaw(Quaternion(ann["rotation"])), ann["size"][0], ann["size"][1], ann["category_name"])
            self._ann[ann["token"]] = rec
        return rec

    def _color(self, base: tuple, step: int, n: int) -> tuple:
        key = (base, step, n)
        c = self._fades.get(key)
        if c is None:
            from nuscenes.prediction.input_representation.agents import fade_color

            c = self._fades[key] = tuple(float(v) for v in (fade_color(base, step, n - 1) if n > 1 else base))
        return c

    def _sample_tracks(self, sample_token: str) -> dict:
        """Per sample (cached, LRU): the boxes AgentBoxesWithFadedHistory draws, in its order (per
        annotation of the sample, its ``history_s`` of past boxes oldest first, then the present
        box), with each row's colour for "another agent" and for "the target"."""
        with self._lock:  # a Dask worker may run several threads over one rasterizer
            hit = self._tracks.pop(sample_token, None)
            if hit is not None:
                self._tracks[sample_token] = hit
                return hit
        from nuscenes.prediction.input_representation.agents import default_colors

        helper = self.helper
        past = helper.get_past_for_sample(sample_token, self.cfg.history_s, in_agent_frame=False, just_xy=False)
        tracks = {tok: anns[::-1] for tok, anns in past.items()}  # reverse_history
        for ann in helper.get_annotations_for_sample(sample_token):  # add_present_time_to_history
            tracks.setdefault(ann["instance_token"], []).append(ann)
        rows, other, target, inst_of_row, bad = [], [], [], [], {}
        inst_ids = {tok: k for k, tok in enumerate(tracks)}
        for inst, anns in tracks.items():
            for i, ann in enumerate(anns):
                x, y, yaw, w, length, cat = self._pose(ann)
                rows.append((x, y, yaw, w, length))
                try:
                    other.append(self._color(tuple(float(v) for v in default_colors(cat)), i, len(anns)))
                except ValueError as exc:  # the devkit raises only when it draws this agent
                    bad[inst_ids[inst]] = exc
                    other.append((0.0, 0.0, 0.0))
                target.append(self._color(TARGET_COLOR, i, len(anns)))
                inst_of_row.append(inst_ids[inst])
        a = np.array(rows, dtype=np.float64).reshape(-1, 5)
        entry = {"rows": a, "other": np.array(other).reshape(-1, 3), "target": np.array(target).reshape(-1, 3),
                 "inst": np.array(inst_of_row, dtype=np.int64), "ids": inst_ids, "bad": bad}
        with self._lock:
            self._tracks[sample_token] = entry
            while len(self._tracks) > self.track_cache_size:
                self._tracks.popitem(last=False)
        return entry

    def agent_boxes(self, instance_token: str, sample_token: str) -> AgentBoxes:
        """The sample's boxes coloured for this target agent (red, faded; the others by category)."""
        t = self._sample_tracks(sample_token)
        me = t["ids"].get(instance_token, -1)
        for inst, exc in t["bad"].items():
            if inst != me:
                raise exc
        is_me = (t["inst"] == me)[:, None]
        a = t["rows"]
        return AgentBoxes(a[:, 0:2], a[:, 2], a[:, 3], a[:, 4], np.where(is_me, t["target"], t["other"]))

    def render(self, instance_token: str, sample_token: str) -> np.ndarray:
        """uint8 [H, W, 3] RGB raster of one prediction sample."""
        ann = self.helper.get_sample_annotation(instance_token, sample_token)
        x, y, yaw = self._pose(ann)[:3]
        geom = self.map_geometry(self.helper.get_map_name_from_sample_token(sample_token))
        return self.canvas.render(geom, x, y, yaw, self.agent_boxes(instance_token, sample_token))
