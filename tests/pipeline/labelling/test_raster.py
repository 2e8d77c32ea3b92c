"""Rasters: the cached-query renderer equals the plain devkit, and the picture is agent-centric."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.labelling.raster import DevkitRasterizer
from pipeline.labelling.raster_config import RASTER_PRESETS, get_preset


def test_presets_cover_the_paper_area():
    for cfg in RASTER_PRESETS.values():
        assert cfg.shape == (cfg.size_px, cfg.size_px, 3)
        assert (cfg.meters_ahead, cfg.meters_behind, cfg.meters_left, cfg.meters_right) == (39, 9, 24, 24)
    assert get_preset("paper").size_px == 480 and get_preset("cpu").resolution_m == 0.5
    with pytest.raises(ValueError, match="unknown raster preset"):
        get_preset("huge")


@pytest.fixture(scope="module")
def helper(mini_world):
    from pipeline.devkit import load_devkit

    return load_devkit(str(mini_world), "v1.0-mini")[1]


def _tokens(mini_world, n=6):
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split

    toks = get_prediction_challenge_split("mini_train", dataroot=str(mini_world))
    return [t.split("_") for t in toks[:: max(1, len(toks) // n)][:n]]


def test_cached_renderer_is_pixel_identical_to_the_devkit(mini_world, helper):
    plain = DevkitRasterizer(helper, get_preset("cpu"), cached=False)
    fast = DevkitRasterizer(helper, get_preset("cpu"))
    for inst, samp in _tokens(mini_world):
        np.testing.assert_array_equal(fast.render(inst, samp), plain.render(inst, samp))


def test_target_agent_is_red_at_the_agent_pixel(mini_world, helper):
    cfg = get_preset("cpu")
    r = DevkitRasterizer(helper, cfg)
    row, col = int(cfg.meters_ahead / cfg.resolution_m), int(cfg.meters_left / cfg.resolution_m)
    for inst, samp in _tokens(mini_world, 3):
        img = r.render(inst, samp)
        assert img.shape == (96, 96, 3) and img.dtype == np.uint8
        patch = img[row - 3 : row + 3, col - 3 : col + 3].reshape(-1, 3)
        # The devkit draws the target agent in pure red (255, 0, 0), RGB.
        assert ((patch[:, 0] == 255) & (patch[:, 1] == 0) & (patch[:, 2] == 0)).any()
