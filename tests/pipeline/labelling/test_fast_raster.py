"""The fast renderer draws the devkit's raster: hand-computed pixels, its pieces bit-equal to the
devkit's functions, and whole rasters equal to the devkit's on the mini world at every preset."""

from __future__ import annotations

import colorsys

import cv2
import numpy as np
import pytest
import shapely
from typer.testing import CliRunner

from pipeline.labelling.fast_raster import (
    LAYER_COLORS,
    LAYER_NAMES,
    AgentBoxes,
    FastRasterizer,
    MapGeometry,
    RasterCanvas,
    box_corners,
    lane_colors,
)
from pipeline.labelling.raster import DevkitRasterizer, make_rasterizer
from pipeline.labelling.raster_config import RENDERERS, get_preset

WHITE, RED, CYAN = (255, 255, 255), (255, 0, 0), (0, 255, 255)


def _geometry(drivable=(), lanes=()) -> MapGeometry:
    """A map of drivable polygons only, and lanes given as (polygon, poses [n, 3])."""
    lanes = list(lanes)
    return MapGeometry([list(drivable), [], []], [p for p, _ in lanes], lambda i: lanes[i][1])


def _one_agent(x, y, yaw, width=2.0, length=4.0) -> AgentBoxes:
    return AgentBoxes(np.array([[x, y]]), np.array([yaw]), np.array([width]), np.array([length]), np.array([RED], float))


# --- hand-computed rasters (cpu preset: 0.5 m/px, 156 px work canvas, crop rows 0..95, cols 30..125)


def test_square_drivable_area_and_agent_heading_north():
    """Agent at (100, 100) heading north (yaw pi/2: no rotation anywhere), a 20 x 20 m drivable square
    x 90..110, y 95..115, a 2 x 4 m box. Canvas px = (metres - agent + 39) * 2, so the square spans
    canvas cols 58..98 and y-up rows 68..108; the devkit flips rows (155 - r) and crops cols from 30:
    rows 47..87, cols 28..68 (fillPoly includes the boundary). The box centre is canvas px (78, 78),
    4 px wide and 8 px long: rows 74..82, cols 76..80 -> crop cols 46..50, drawn on top in red."""
    canvas = RasterCanvas(get_preset("cpu"))
    square = shapely.box(90, 95, 110, 115)
    img = canvas.render(_geometry([square]), 100.0, 100.0, np.pi / 2, _one_agent(100.0, 100.0, np.pi / 2))
    want = np.zeros((96, 96, 3), np.uint8)
    want[47:88, 28:69] = WHITE
    want[74:83, 46:51] = RED
    np.testing.assert_array_equal(img, want)


def test_agent_heading_east_sees_the_road_ahead_going_up():
    """Same agent heading east (yaw 0): a 30 m x 4 m strip ahead of it (x 100..130, y 98..102) must
    appear above the agent, centred on its column. The devkit rotates the polygons by -270 deg about
    the agent: local (x, y) = (-dy, dx), i.e. x -2..2, y 0..30 -> canvas cols 74..82, y-up rows 78..138
    -> image rows 17..77, crop cols 44..52. (The polygon layers sit one row above the agent layer:
    the devkit's flip maps y-up row r to 155 - r while the agent is drawn at row 78: a devkit quirk
    kept on purpose.) The box, rotated by 90 deg with the image, is again rows 74..82, cols 46..50."""
    canvas = RasterCanvas(get_preset("cpu"))
    strip = shapely.box(100, 98, 130, 102)
    img = canvas.render(_geometry([strip]), 100.0, 100.0, 0.0, _one_agent(100.0, 100.0, 0.0))
    want = np.zeros((96, 96, 3), np.uint8)
    want[17:78, 44:53] = WHITE
    want[74:83, 46:51] = RED
    np.testing.assert_array_equal(img, want)


def test_lane_along_the_heading_is_cyan_and_7_px_wide():
    """A lane along the agent's heading: hue = angle difference + pi = 180 deg -> cyan (0, 255, 255),
    drawn with cv2 thickness 5, which OpenCV paints 7 px wide (centre +- 3 px), on the agent's column:
    canvas cols 75..81 -> crop cols 45..51, at every resolution."""
    canvas = RasterCanvas(get_preset("cpu"))
    ys = np.arange(80.0, 121.0)
    poses = np.stack([np.full_like(ys, 100.0), ys, np.full_like(ys, np.pi / 2)], axis=1)
    lane = (shapely.box(98, 80, 102, 120), poses)
    img = canvas.render(_geometry(lanes=[lane]), 100.0, 100.0, np.pi / 2, AgentBoxes.empty())
    band = img[40:90]
    assert (band[:, 45:52] == CYAN).all()
    assert not band[:, :45].any() and not band[:, 52:].any()


def test_empty_map_and_no_agents_is_black():
    canvas = RasterCanvas(get_preset("test"))
    img = canvas.render(_geometry(), 0.0, 0.0, 0.3, AgentBoxes.empty())
    assert img.shape == (32, 32, 3) and img.dtype == np.uint8 and not img.any()


# --- the vectorised pieces equal the devkit's / OpenCV's scalar functions, bit for bit


def test_lane_colors_equal_the_devkits_color_by_yaw():
    from nuscenes.prediction.input_representation.static_layers import color_by_yaw

    rng = np.random.default_rng(0)
    lane_yaw = np.r_[rng.uniform(-np.pi, np.pi, 500), 0.0, np.pi / 2, -np.pi, np.pi, 1.0]
    for agent_yaw in (-np.pi, -1.0, 0.0, 0.7, np.pi / 2, np.pi):
        ours = lane_colors(agent_yaw, lane_yaw)
        ref = np.array([color_by_yaw(agent_yaw, y) for y in lane_yaw])
        np.testing.assert_array_equal(ours, ref)
    assert tuple(lane_colors(0.3, np.array([0.3]))[0]) == CYAN
    assert colorsys.hsv_to_rgb(0.5, 1, 1) == (0, 1, 1)


def test_box_corners_equal_cv2_boxpoints():
    rng = np.random.default_rng(1)
    n = 2000
    cx, cy = rng.integers(-50, 800, n).astype(float), rng.integers(-50, 800, n).astype(float)
    length, width = rng.uniform(1, 60, n), rng.uniform(1, 30, n)
    angle = rng.uniform(-180, 180, n)
    ref = np.stack([cv2.boxPoints(((cx[i], cy[i]), (length[i], width[i]), angle[i])) for i in range(n)])
    np.testing.assert_array_equal(box_corners(cx, cy, length, width, angle), ref)


# --- against the devkit on the mini world


@pytest.fixture(scope="module")
def helper(mini_world):
    from pipeline.devkit import load_devkit

    return load_devkit(str(mini_world), "v1.0-mini")[1]


def _tokens(mini_world, n: int) -> list[tuple[str, str]]:
    """n tokens strided over both mini splits (all 10 scenes, both maps)."""
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split

    toks = [*get_prediction_challenge_split("mini_train", dataroot=str(mini_world)),
            *get_prediction_challenge_split("mini_val", dataroot=str(mini_world))]
    return [tuple(t.split("_")) for t in toks[:: max(1, len(toks) // n)][:n]]


def test_layer_names_and_colors_are_the_devkits(helper):
    from nuscenes.prediction.input_representation.static_layers import StaticLayerRasterizer

    ref = StaticLayerRasterizer(helper)
    assert tuple(ref.layer_names) == LAYER_NAMES
    assert tuple(tuple(c) for c in ref.colors) == LAYER_COLORS


def _agreement(a: np.ndarray, b: np.ndarray) -> dict:
    """Pixel agreement numbers between two rasters (reported on failure)."""
    same = (a == b).all(-1)
    close = (np.abs(a.astype(int) - b.astype(int)) <= 2).all(-1)
    da, db = (a == WHITE).all(-1), (b == WHITE).all(-1)
    union = (da | db).sum()
    return {"identical": same.mean(), "within_2": close.mean(),
            "drivable_iou": (da & db).sum() / union if union else 1.0, "n_diff": int((~same).sum())}


@pytest.mark.parametrize(("preset", "n"), [("test", 16), ("cpu", 16), ("paper", 2)])
def test_fast_raster_equals_the_devkit(mini_world, helper, preset, n):
    """Measured on 376 (cpu), 376 (test) and 47 (paper) strided mini-world samples (and 30 random ones each) before fixing this bound:
    every raster was pixel-identical to the devkit's. So the bound is equality, with the agreement
    numbers in the message should a library upgrade ever break it."""
    cfg = get_preset(preset)
    dev, fast = DevkitRasterizer(helper, cfg), FastRasterizer(helper, cfg)
    h, w = cfg.shape[:2]
    row, col = int(cfg.meters_ahead / cfg.resolution_m), int(cfg.meters_left / cfg.resolution_m)
    for inst, samp in _tokens(mini_world, n):
        a, b = dev.render(inst, samp), fast.render(inst, samp)
        assert b.shape == (h, w, 3) and b.dtype == np.uint8
        assert np.array_equal(a, b), (preset, inst, samp, _agreement(a, b))
        # The target agent is red at the agent pixel (at 1.5 m/px the bilinear rotation blurs its
        # ~1 x 3 px box into dark reds, so there only "red-dominant, no green or blue").
        patch = b[row - 1 : row + 2, col - 1 : col + 2].reshape(-1, 3).astype(int)
        if preset == "test":
            assert ((patch[:, 0] > 0) & (patch[:, 1] == 0) & (patch[:, 2] == 0)).any(), patch
        else:
            assert (patch == RED).all(-1).any(), patch


def test_renderer_choice_enters_the_raster_config(helper):
    assert RENDERERS == ("fast", "devkit")
    fast, dev = get_preset("cpu"), get_preset("cpu", "devkit")
    assert fast.renderer == "fast" and fast.as_dict()["renderer"] == "fast"
    assert dev.as_dict() != fast.as_dict()  # so the dataset hash differs
    assert isinstance(make_rasterizer(helper, fast), FastRasterizer)
    assert isinstance(make_rasterizer(helper, dev), DevkitRasterizer)
    with pytest.raises(ValueError, match="unknown raster renderer"):
        get_preset("cpu", "opengl")


def test_cli_rejects_an_unknown_renderer(mini_world, tmp_path):
    from pipeline.cli.label import app

    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["build", "--dataroot", str(mini_world), "--out", str(out), "--renderer", "opengl",
                                   "--workers", "0", "--quiet"])
    assert res.exit_code == 2
    assert "unknown raster renderer 'opengl'" in res.output
    assert not out.exists() or not any(out.iterdir())
