"""Build :class:`~pipeline.rulekit.api.MapIndex` objects: from a devkit ``NuScenesMap`` (cached
per dataroot × location) or from plain coordinate lists (golden scenes, tests).

Per layer: one entry per polygon, with an STRtree over them. ``drivable_area`` records hold a
*list* of polygons (``polygon_tokens``): each polygon becomes its own entry (the record token
and record repeated), which keeps STRtree envelopes tight on the real maps' huge drivable
areas. Invalid polygons (self-touching rings occur in real map expansion data) are repaired
with ``shapely.make_valid`` and their polygonal part kept.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np
import shapely
from shapely import STRtree

from pipeline.rulekit.api import INDEXED_LAYERS, MapIndex, MapLayer

#: Line layers indexed as LineStrings beside the polygon layers (when the map has them).
INDEXED_LINE_LAYERS: tuple[str, ...] = ("traffic_light",)


def _polygonal(geom):
    if geom.is_valid:
        return geom
    fixed = shapely.make_valid(geom)
    if isinstance(fixed, shapely.GeometryCollection):
        parts = [g for g in fixed.geoms if isinstance(g, shapely.Polygon | shapely.MultiPolygon)]
        fixed = shapely.union_all(parts) if parts else shapely.Polygon()
    return fixed


def make_layer(name: str, tokens: Iterable[str], geoms: Iterable, records: Iterable[dict]) -> MapLayer:
    """A :class:`MapLayer` from parallel sequences (the STRtree is built here)."""
    geoms_arr = np.empty(0, dtype=object)
    geoms_list = list(geoms)
    if geoms_list:
        geoms_arr = np.empty(len(geoms_list), dtype=object)
        geoms_arr[:] = geoms_list
    tokens_arr = np.array(list(tokens), dtype=object)
    recs = tuple(records)
    if not (len(tokens_arr) == len(geoms_arr) == len(recs)):
        raise ValueError(f"layer {name}: tokens/geoms/records lengths differ")
    return MapLayer(name=name, tokens=tokens_arr, geoms=geoms_arr, records=recs, tree=STRtree(geoms_arr))


def _approach_yaws_from_lanes(nusc_map, stop_layer: MapLayer, lane_layers: list[MapLayer]) -> list[float | None]:
    """Travel direction through each stop line from the lane arclines that cross it."""
    from nuscenes.map_expansion.arcline_path_utils import discretize_lane

    out: list[float | None] = []
    poses_cache: dict[str, np.ndarray] = {}
    for poly in stop_layer.geoms:
        c = np.array(poly.centroid.coords[0])
        best, best_d = None, np.inf
        for layer in lane_layers:
            for i in layer.tree.query(poly, predicate="intersects"):
                tok = layer.tokens[i]
                if tok not in poses_cache:
                    paths = nusc_map.arcline_path_3.get(tok)
                    poses_cache[tok] = (np.array(discretize_lane(paths, resolution_meters=0.5))
                                        if paths else np.zeros((0, 3)))
                poses = poses_cache[tok]
                if len(poses) == 0:
                    continue
                d = np.hypot(poses[:, 0] - c[0], poses[:, 1] - c[1])
                m = int(np.argmin(d))
                if d[m] < best_d:
                    best, best_d = float(poses[m, 2]), float(d[m])
        out.append(best)
    return out


def build_map_index(nusc_map, layers: Iterable[str] = INDEXED_LAYERS) -> MapIndex:
    """Index the polygon layers (and ``traffic_light`` lines) of a devkit ``NuScenesMap``.

    Stop-line records get ``_approach_yaw`` (the heading of the lane that crosses the line,
    nearest to its centroid) and ``_approach_source = "lane"`` in a copy of the record, used by
    :func:`pipeline.rulekit.geometry.stop_line_frames`.
    """
    built: dict[str, MapLayer] = {}
    for name in layers:
        records = getattr(nusc_map, name, None)
        if records is None:
            continue
        toks, geoms, recs = [], [], []
        for rec in records:
            ptoks = rec["polygon_tokens"] if "polygon_tokens" in rec else [rec["polygon_token"]]
            for pt in ptoks:
                toks.append(rec["token"])
                geoms.append(_polygonal(nusc_map.extract_polygon(pt)))
                recs.append(dict(rec))
        built[name] = make_layer(name, toks, geoms, recs)
    for name in INDEXED_LINE_LAYERS:
        records = getattr(nusc_map, name, None)
        if records:
            built[name] = make_layer(
                name, [r["token"] for r in records],
                [nusc_map.extract_line(r["line_token"]) for r in records], [dict(r) for r in records],
            )
    if "stop_line" in built:
        lane_layers = [built[n] for n in ("lane", "lane_connector") if n in built]
        yaws = _approach_yaws_from_lanes(nusc_map, built["stop_line"], lane_layers) if lane_layers else []
        sl = built["stop_line"]
        recs = list(sl.records)
        for i, yaw in enumerate(yaws):
            if yaw is not None:
                recs[i] = {**recs[i], "_approach_yaw": yaw, "_approach_source": "lane"}
        built["stop_line"] = MapLayer(sl.name, sl.tokens, sl.geoms, tuple(recs), sl.tree)
    return MapIndex(location=nusc_map.map_name, layers=built)


def map_index_from_geoms(location: str, layers: Mapping[str, Iterable[Mapping]]) -> MapIndex:
    """A MapIndex without the devkit: ``layers[name]`` is a list of records, each a dict with
    ``token``, ``polygon`` (exterior ``[[x, y], ...]``, optional ``holes``: list of rings) or
    ``line`` (``[[x, y], ...]``), plus any record fields (``stop_line_type``,
    ``is_intersection``, ``_approach_yaw``, ...)."""
    built: dict[str, MapLayer] = {}
    for name in (*INDEXED_LAYERS, *INDEXED_LINE_LAYERS, *layers.keys()):
        if name in built:
            continue
        recs = [dict(r) for r in layers.get(name, [])]
        geoms = []
        for r in recs:
            if "polygon" in r:
                geoms.append(shapely.Polygon(r.pop("polygon"), r.pop("holes", None) or None))
            elif "line" in r:
                geoms.append(shapely.LineString(r.pop("line")))
            else:
                raise ValueError(f"layer {name}: record {r.get('token')} has neither 'polygon' nor 'line'")
        built[name] = make_layer(name, [r["token"] for r in recs], geoms, recs)
    return MapIndex(location=location, layers=built)


class MapFileError(ValueError):
    """A map expansion file the devkit cannot use (wrong version, wrong shape, not JSON)."""


_CACHE: dict[tuple[str, str], MapIndex] = {}
_LOCK = threading.Lock()


def load_map_index(dataroot: str | Path, location: str) -> MapIndex:
    """The MapIndex of ``<dataroot>/maps/expansion/<location>.json``, built once per process
    (cache keyed by the resolved dataroot, the location and the JSON's mtime and size)."""
    from pipeline.devkit import load_map

    path = Path(dataroot).resolve() / "maps" / "expansion" / f"{location}.json"
    if not path.is_file():
        raise FileNotFoundError(f"map expansion file {path} is missing; install the nuScenes map expansion (v1.3) under <dataroot>/maps/expansion/")
    st = path.stat()
    key = (str(path), f"{location}:{st.st_mtime_ns}:{st.st_size}")
    with _LOCK:
        if key not in _CACHE:
            try:
                nusc_map = load_map(Path(dataroot).resolve(), location)
            except Exception as exc:  # the devkit raises bare Exception / KeyError / JSON errors
                raise MapFileError(
                    f"map expansion file {path} cannot be read by the devkit ({type(exc).__name__}: "
                    f"{str(exc).replace('(%s)', '').strip()}); it must be nuScenes map expansion v1.3: "
                    "re-download it, or regenerate the world with `shift-label world`") from None
            _CACHE[key] = build_map_index(nusc_map)
        return _CACHE[key]


def clear_cache() -> None:
    with _LOCK:
        _CACHE.clear()
