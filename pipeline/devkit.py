"""The project's one seam to nuscenes-devkit: every devkit object is constructed here.

Every construction of a devkit object in ``pipeline/`` and ``bench/`` goes through this module:
:func:`load_nuscenes` (the tables), :func:`predict_helper` and :func:`load_devkit` (tables plus
``PredictHelper``), :func:`load_map` (one map expansion, ``NuScenesMap``) and
:func:`prediction_split` (the challenge split's ``<instance>_<sample>`` tokens). Beside them, two
facts of the dataset every part shares: :data:`VERSION_SPLITS` (the challenge splits of each
version) and :func:`city_of` (a map location's city). Each loader applies the
project's devkit shims (below, :func:`apply_shims`) before the devkit is used and passes the
project's settings (``verbose=False``; dataroots as strings). Another dataset (a devkit-like
source of tables, maps and prediction splits) would be added behind these functions; their
callers would not change.

The objects returned are the devkit's own (``NuScenes``, ``PredictHelper``, ``NuScenesMap``; the
devkit's classes may build more internally, e.g. ``StaticLayerRasterizer`` its maps), and code
that works on them by design still imports the devkit's modules itself, constructing no tables,
helper or map of its own: the devkit renderer (``pipeline.labelling.raster.DevkitRasterizer``,
the devkit's ``InputRepresentation``) and the fast renderer's colour/lane helpers it must match
pixel for pixel (``pipeline.labelling.fast_raster``), the devkit's prediction metrics
(``pipeline.devkit_eval``), pure functions (``quaternion_yaw``, ``discretize_lane``: labelling's
samples, ``pipeline.predict_input``, ``pipeline.rulekit.mapindex``), the devkit's
scene-name split lists the generated world reproduces (``pipeline.world.presets``) and the
devkit's map API docstrings as retrieval passages (``pipeline.authoring.corpus``). The tests
under ``tests/pipeline/world`` load the generated world with the plain devkit on purpose.

Shims: fixes for nuscenes-devkit 1.2.0 under shapely 2, installed once by :func:`apply_shims`
(every loader here calls it; calling it again is a no-op):

1. ``descartes.PolygonPatch`` (descartes 1.1.0) calls ``np.asarray`` on shapely rings, which
   shapely 2 no longer supports (``IndexError: too many indices``); every map render
   (``render_map_patch``, ``render_layers``, ``render_record``...) goes through it. We replace it,
   in ``descartes`` (the devkit calls ``descartes.PolygonPatch``), by a matplotlib ``PathPatch``
   built from the exterior and interior rings (holes drawn as holes).
2. ``NuScenesMapExplorer.mask_for_lines`` iterates a ``MultiLineString`` directly (``TypeError:
   not iterable`` in shapely 2). It is reached from ``get_map_mask`` / ``StaticLayerRasterizer``
   with line layers whenever a patch cuts a divider into pieces. The replacement iterates
   ``.geoms``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

_APPLIED = False
ORIGINALS: dict = {}  # what apply_shims() replaced (for tests and for undoing)


# ----------------------------------------------------------------------------- shims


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


def apply_shims() -> None:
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


def shims_applied() -> bool:
    return _APPLIED


# ----------------------------------------------------------------------------- loaders


def load_nuscenes(dataroot: str | Path, version: str):
    """The devkit's ``NuScenes`` tables of ``<dataroot>/<version>`` (shims applied, quiet)."""
    apply_shims()
    from nuscenes import NuScenes

    return NuScenes(version=version, dataroot=str(dataroot), verbose=False)


def predict_helper(nusc):
    """The devkit's ``PredictHelper`` over tables from :func:`load_nuscenes`."""
    apply_shims()
    from nuscenes.prediction import PredictHelper

    return PredictHelper(nusc)


def load_devkit(dataroot: str | Path, version: str):
    """(NuScenes, PredictHelper) of ``<dataroot>/<version>`` with the shims applied."""
    nusc = load_nuscenes(dataroot, version)
    return nusc, predict_helper(nusc)


def load_map(dataroot: str | Path, location: str):
    """The devkit's ``NuScenesMap`` of ``<dataroot>/maps/expansion/<location>.json`` (shims applied)."""
    apply_shims()
    from nuscenes.map_expansion.map_api import NuScenesMap

    return NuScenesMap(dataroot=str(dataroot), map_name=location)


def prediction_split(split: str, dataroot: str | Path) -> list[str]:
    """The ``<instance>_<sample>`` tokens of a prediction-challenge split of ``dataroot``."""
    apply_shims()
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split

    return get_prediction_challenge_split(split, dataroot=str(dataroot))


# ----------------------------------------------------------------------------- dataset facts

#: The prediction-challenge splits of each devkit version, in the order a build lays out its
#: samples (``sample_idx``).
VERSION_SPLITS: dict[str, tuple[str, ...]] = {
    "v1.0-mini": ("mini_train", "mini_val"),
    "v1.0-trainval": ("train", "train_val", "val"),
}


def city_of(location: str) -> str:
    """The city of a map location: ``"boston"`` (boston-seaport), else ``"singapore"`` (the three
    singapore-* maps)."""
    return "boston" if location.startswith("boston") else "singapore"
