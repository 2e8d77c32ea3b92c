"""Agent-centric BEV rasters (the paper's CoverNet input): the devkit's picture, two renderers.

The picture is the devkit's own ``InputRepresentation(StaticLayerRasterizer,
AgentBoxesWithFadedHistory, Rasterizer)`` at the preset's resolution: the reference every nuScenes
CoverNet baseline was trained on. ``RasterConfig.renderer`` picks who draws it:

- ``"fast"`` (default): :mod:`pipeline.labelling.fast_raster`, our re-implementation with STRtree
  queries and vectorised geometry over the same OpenCV primitives; pixel-identical to the devkit
  on the tested samples at every preset and ~10x faster (bench/results/raster.md);
- ``"devkit"``: the devkit's classes themselves (with memoised map queries, below).

The renderer is part of the raster config, hence of the dataset hash and the manifest. Layers: drivable area (white), ped crossings (slate grey), walkways (blue) and
lanes coloured by heading; agent boxes with 1 s of faded history (target agent red).

Devkit geometry: the square work canvas is ``2 * max(ahead, behind, left, right)`` metres, cropped
to rows ``[0, (ahead + behind) / res)`` and columns centred on the agent, so the output is
``(ahead + behind) / res`` x ``(left + right) / res`` pixels with the agent at row ``ahead / res``.
``resolution`` is metres per pixel (the devkit's docstrings sometimes say pixels per metre).
Note the devkit draws lanes with cv2 thickness 5 at every resolution (OpenCV paints a 7 px wide
stroke), so lanes look wider at coarse presets (10.5 m at the test preset).

Speed: the devkit rebuilds every shapely polygon of a layer from its node tokens on every query
(``extract_polygon``) and re-discretises every nearby lane's arcline path per sample.
:func:`cache_map_queries` memoises those two pure functions per map (geometry is immutable),
leaving all of the devkit's drawing code untouched, so the rasters are pixel-identical to the
plain devkit's (tested) and ~2x faster than it. Memoised, the devkit renderer takes 41.7 / 44.1 /
138.2 ms CPU per sample at the test / cpu / paper presets on the mini world, the fast one 3.76 /
4.15 / 20.66 ms (bench/results/raster.md).
"""

from __future__ import annotations

import numpy as np

from pipeline.labelling.raster_config import RENDERERS, RasterConfig


def make_rasterizer(helper, cfg: RasterConfig):
    """The renderer that ``cfg.renderer`` names; both have ``render(instance, sample) -> uint8 [H, W, 3]``."""
    if cfg.renderer == "fast":
        from pipeline.labelling.fast_raster import FastRasterizer

        return FastRasterizer(helper, cfg)
    if cfg.renderer == "devkit":
        return DevkitRasterizer(helper, cfg)
    raise ValueError(f"unknown raster renderer {cfg.renderer!r}; choose one of {list(RENDERERS)}")


def cache_map_queries(nusc_map) -> None:
    """Memoise ``extract_polygon`` and ``discretize_lanes`` of one ``NuScenesMap`` (in place).

    Both are pure functions of the immutable map JSON; the devkit calls them per record per
    query. Instance attributes shadow the methods, and every devkit code path calls them through
    the ``NuScenesMap`` instance (``self.map_api.extract_polygon``), so all queries benefit.
    """
    if getattr(nusc_map, "_shift_cached", False):
        return
    polygons: dict[str, object] = {}
    lanes: dict[tuple[str, float], list] = {}
    extract = nusc_map.extract_polygon
    discretize = nusc_map.discretize_lanes

    def extract_polygon(polygon_token: str):
        poly = polygons.get(polygon_token)
        if poly is None:
            poly = polygons[polygon_token] = extract(polygon_token)
        return poly

    def discretize_lanes(tokens, resolution_meters: float):
        missing = [t for t in tokens if (t, resolution_meters) not in lanes]
        if missing:
            for tok, poses in discretize(missing, resolution_meters).items():
                lanes[(tok, resolution_meters)] = poses
        # Fresh lists: callers may mutate what they get back.
        return {t: list(lanes[(t, resolution_meters)]) for t in tokens}

    nusc_map.extract_polygon = extract_polygon
    nusc_map.discretize_lanes = discretize_lanes
    nusc_map._shift_cached = True


class DevkitRasterizer:
    """The devkit's InputRepresentation at a preset's resolution and extent.

    ``cached=True`` (the default) memoises the devkit's map queries (:func:`cache_map_queries`);
    ``cached=False`` is the plain devkit, kept for the agreement test and the benchmark.
    """

    def __init__(self, helper, cfg: RasterConfig, cached: bool = True):
        from nuscenes.prediction.input_representation.agents import AgentBoxesWithFadedHistory
        from nuscenes.prediction.input_representation.combinators import Rasterizer
        from nuscenes.prediction.input_representation.interface import InputRepresentation
        from nuscenes.prediction.input_representation.static_layers import StaticLayerRasterizer

        extent = dict(
            resolution=cfg.resolution_m,
            meters_ahead=cfg.meters_ahead,
            meters_behind=cfg.meters_behind,
            meters_left=cfg.meters_left,
            meters_right=cfg.meters_right,
        )
        self.cfg = cfg
        static = StaticLayerRasterizer(helper, **extent)
        if cached:
            for nusc_map in static.maps.values():
                cache_map_queries(nusc_map)
        agents = AgentBoxesWithFadedHistory(helper, seconds_of_history=cfg.history_s, **extent)
        self.rep = InputRepresentation(static, agents, Rasterizer())

    def render(self, instance_token: str, sample_token: str) -> np.ndarray:
        """uint8 [H, W, 3] RGB raster of one prediction sample."""
        img = self.rep.make_input_representation(instance_token, sample_token)
        if img.shape != self.cfg.shape:
            raise ValueError(f"raster shape {img.shape} differs from the preset's {self.cfg.shape}")
        return img.astype(np.uint8, copy=False)
