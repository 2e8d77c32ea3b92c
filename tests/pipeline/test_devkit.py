"""The devkit seam (pipeline.devkit): the two shapely-2 shims for nuscenes-devkit 1.2.0, which
every loader applies."""

from __future__ import annotations

import numpy as np
import pytest
from shapely.geometry import LineString, MultiLineString, Polygon

from pipeline import devkit


def test_apply_is_idempotent_and_installs_both():
    import descartes
    from nuscenes.map_expansion.map_api import NuScenesMapExplorer

    devkit.apply_shims()
    devkit.apply_shims()
    assert devkit.shims_applied()
    assert descartes.PolygonPatch is devkit.polygon_patch
    assert NuScenesMapExplorer.mask_for_lines is devkit.mask_for_lines


def test_polygon_patch_draws_holes_as_holes():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ring = Polygon([(0, 0), (10, 0), (10, 10), (0, 10)], holes=[[(3, 3), (7, 3), (7, 7), (3, 7)]])
    fig = plt.figure(figsize=(1, 1), dpi=100)
    ax = fig.add_axes((0, 0, 1, 1))
    ax.set_xlim(0, 10)
    ax.set_ylim(0, 10)
    ax.axis("off")
    ax.add_patch(
        devkit.polygon_patch(ring, fc="k", ec="none")
    )  # descartes 1.1.0 fails here under shapely 2
    fig.canvas.draw()
    img = np.asarray(fig.canvas.buffer_rgba())[..., :3]
    plt.close(fig)
    assert img[90, 10].max() < 50  # filled ring (x=1, y=1; rows count from the top)
    assert img[50, 50].min() > 200  # the hole stays empty


def test_original_descartes_fails_under_shapely2():
    """Guards the reason for the shim: if this starts passing, the shim can go."""
    devkit.apply_shims()
    with pytest.raises((IndexError, TypeError, ValueError)):
        devkit.ORIGINALS["PolygonPatch"](Polygon([(0, 0), (1, 0), (1, 1)]))
    with pytest.raises(TypeError):
        devkit.ORIGINALS["mask_for_lines"](
            MultiLineString([[(1, 1), (10, 1)], [(1, 6), (10, 6)]]), np.zeros((12, 12), np.uint8)
        )


def test_mask_for_lines_handles_multilinestring():
    lines = MultiLineString([[(1, 1), (10, 1)], [(1, 6), (10, 6)]])
    mask = devkit.mask_for_lines(lines, np.zeros((12, 12), np.uint8))
    assert mask[1, 5] == 1 and mask[6, 5] == 1 and mask[3:5, 5].sum() == 0
    single = devkit.mask_for_lines(LineString([(0, 3), (11, 3)]), np.zeros((12, 12), np.uint8))
    assert single[3].sum() == 12


def test_get_map_mask_with_divider_cut_into_pieces(mini_world):
    """A patch that cuts a road divider into several pieces used to raise TypeError."""
    m = devkit.load_map(mini_world, "singapore-queenstown")
    # A patch over the S-bend of the east arm, rotated so the curved divider leaves and re-enters.
    mask = m.get_map_mask(
        (285.0, 203.0, 24.0, 6.0), 80.0, ["road_divider", "lane_divider"], (60, 240)
    )
    assert mask.shape == (2, 60, 240) and mask[0].sum() > 0


def test_loaders_apply_the_shims_and_return_the_devkits_objects(mini_world):
    from nuscenes import NuScenes
    from nuscenes.map_expansion.map_api import NuScenesMap
    from nuscenes.prediction import PredictHelper

    nusc, helper = devkit.load_devkit(mini_world, "v1.0-mini")
    assert devkit.shims_applied()
    assert isinstance(nusc, NuScenes) and isinstance(helper, PredictHelper) and helper.data is nusc
    assert nusc.dataroot == str(mini_world) and not nusc.verbose
    assert isinstance(devkit.load_map(mini_world, "boston-seaport"), NuScenesMap)
    tokens = devkit.prediction_split("mini_train", mini_world)
    assert tokens and all("_" in t for t in tokens)
