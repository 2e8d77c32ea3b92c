"""Fixes for nuscenes-devkit 1.2.0 under shapely 2, applied once with :func:`apply`.

1. ``descartes.PolygonPatch`` (descartes 1.1.0) calls ``np.asarray`` on shapely rings, which
   shapely 2 no longer supports (``IndexError: too many indices``); every map render
   (``render_map_patch``, ``render_layers``, ``render_record``...) goes through it. We replace it,
   in ``descartes`` (the devkit calls ``descartes.PolygonPatch``), by a matplotlib ``PathPatch``
   built from the exterior and interior rings (holes drawn as holes).
2. ``NuScenesMapExplorer.mask_for_lines`` iterates a ``MultiLineString`` directly (``TypeError:
   not iterable`` in shapely 2). It is reached from ``get_map_mask`` / ``StaticLayerRasterizer``
   with line layers whenever a patch cuts a divider into pieces. The replacement iterates
   ``.geoms``.

Other packages call ``pipeline.devkit_compat.apply()`` before using the devkit; calling it again
is a no-op.
"""

from __future__ import annotations

import numpy as np

_APPLIED = False
ORIGINALS: dict = {}  # what apply() replaced (for tests and for undoing)


def polygon_patch(polygon, **kwargs):
    """A matplotlib patch for a shapely (Multi)Polygon, like ``descartes.PolygonPatch``."""
    from matplotlib.patches import PathPatch
    from matplotlib.path import Path as MplPath
    from shapely.geometry.polygon import orient

    # Exterior counter-clockwise, holes clockwise: matplotlib fills by the non-zero rule.
    geoms = [orient(p, 1.0) for p in getattr(polygon, "geoms", [polygon])]
    verts, codes = [], []
    for poly in geoms:
        for ring in [poly.exterior, *poly.interiors]:
            xy = np.asarray(ring.coords)[:, :2]
            if len(xy) < 3:
                continue
            verts.append(xy)
            c = np.full(len(xy), MplPath.LINETO, dtype=MplPath.code_type)
            c[0], c[-1] = MplPath.MOVETO, MplPath.CLOSEPOLY
            codes.append(c)
    if not verts:
        return PathPatch(MplPath(np.zeros((1, 2))), **kwargs)
    return PathPatch(MplPath(np.concatenate(verts), np.concatenate(codes)), **kwargs)


def mask_for_lines(lines, mask: np.ndarray) -> np.ndarray:
    """Draw a (Multi)LineString into ``mask`` (value 1, thickness 2), as the devkit intends."""
    import cv2

    parts = lines.geoms if hasattr(lines, "geoms") else [lines]
    for line in parts:
        coords = np.asarray(line.coords, dtype=np.float64)[:, :2]
        if len(coords) < 2:
            continue
        cv2.polylines(mask, [coords.astype(np.int32).reshape((-1, 2))], False, 1, 2)
    return mask


def apply() -> None:
    """Install both shims (idempotent)."""
    global _APPLIED
    if _APPLIED:
        return
    import descartes
    import descartes.patch
    from nuscenes.map_expansion import map_api

    ORIGINALS.setdefault("PolygonPatch", descartes.patch.PolygonPatch)
    ORIGINALS.setdefault("mask_for_lines", map_api.NuScenesMapExplorer.mask_for_lines)
    descartes.PolygonPatch = polygon_patch
    descartes.patch.PolygonPatch = polygon_patch
    map_api.NuScenesMapExplorer.mask_for_lines = staticmethod(mask_for_lines)
    _APPLIED = True


def is_applied() -> bool:
    return _APPLIED
