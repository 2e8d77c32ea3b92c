"""The generated mini world loads through the real devkit classes, unmodified."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pytest

from pipeline.world.cities import LOCATIONS
from tests.fixtures.worlds import MINI_VERSION


@pytest.fixture(scope="module")
def nusc(mini_world):
    from nuscenes import NuScenes

    return NuScenes(MINI_VERSION, dataroot=str(mini_world), verbose=False)


@pytest.fixture(scope="module")
def maps(mini_world):
    from nuscenes.map_expansion.map_api import NuScenesMap

    return {loc: NuScenesMap(str(mini_world), loc) for loc in LOCATIONS}


def test_tables_have_the_real_names_and_2hz_scenes(nusc):
    from nuscenes.utils import splits

    assert sorted(s["name"] for s in nusc.scene) == sorted(splits.mini_train + splits.mini_val)
    for sc in nusc.scene:
        assert sc["nbr_samples"] == 40
        stamps, tok = [], sc["first_sample_token"]
        while tok:
            s = nusc.get("sample", tok)
            stamps.append(s["timestamp"])
            tok = s["next"]
        assert len(stamps) == 40 and set(np.diff(stamps)) == {500_000}
    assert {nusc.get("log", s["log_token"])["location"] for s in nusc.scene} == set(LOCATIONS)
    cats = Counter(a["category_name"] for a in nusc.sample_annotation)
    for name in (
        "vehicle.car",
        "vehicle.truck",
        "vehicle.bus.rigid",
        "vehicle.motorcycle",
        "human.pedestrian.adult",
        "movable_object.trafficcone",
        "movable_object.barrier",
    ):
        assert cats[name] > 0, name
    parked = nusc.get(
        "attribute", next(a["token"] for a in nusc.attribute if a["name"] == "vehicle.parked")
    )
    assert any(parked["token"] in a["attribute_tokens"] for a in nusc.sample_annotation)


def test_maps_carry_all_layers_and_stop_line_cues(maps):
    kinds = Counter()
    for loc, m in maps.items():
        assert m.version == "1.3"
        for layer in (
            "lane",
            "lane_connector",
            "ped_crossing",
            "walkway",
            "road_divider",
            "carpark_area",
        ):
            assert getattr(m, layer), (loc, layer)
        assert any(r["is_intersection"] for r in m.road_segment)
        for sl in m.stop_line:
            kinds[sl["stop_line_type"]] += 1
            if sl["stop_line_type"] == "TRAFFIC_LIGHT":
                assert sl["traffic_light_tokens"] and all(
                    c["from_road_block_token"] == sl["road_block_token"] for c in sl["cue"]
                )
            elif sl["stop_line_type"] in ("PED_CROSSING", "TURN_STOP"):
                assert sl["ped_crossing_tokens"] and len(sl["cue"]) == len(
                    sl["ped_crossing_tokens"]
                )
            else:
                assert (
                    sl["cue"] == []
                    and sl["ped_crossing_tokens"] == []
                    and sl["traffic_light_tokens"] == []
                )
        # Every lane and connector has an arcline path and a connectivity entry.
        for rec in m.lane + m.lane_connector:
            assert m.arcline_path_3[rec["token"]] and rec["token"] in m.connectivity
        # Geometry inside the real extents.
        xy = np.array([[n["x"], n["y"]] for n in m.node])
        assert xy.min() >= 60 and xy.max() <= 340
    assert set(kinds) == {"TRAFFIC_LIGHT", "STOP_SIGN", "YIELD", "PED_CROSSING", "TURN_STOP"}


def test_arcline_discretisation_matches_the_lane_graph(maps):
    """Successive lanes/connectors meet: the devkit's discretised end pose of a lane is the start
    of each outgoing one (shared geometry, not just shared tokens)."""
    m = maps["singapore-queenstown"]
    for rec in m.lane + m.lane_connector:
        end = m.discretize_lanes([rec["token"]], 0.5)[rec["token"]][-1]
        for nxt in m.get_outgoing_lane_ids(rec["token"]):
            start = m.discretize_lanes([nxt], 0.5)[nxt][0]
            assert np.hypot(end[0] - start[0], end[1] - start[1]) < 0.05


def test_prediction_split_and_helper(mini_world, nusc):
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split
    from nuscenes.prediction import PredictHelper

    helper = PredictHelper(nusc)
    train = get_prediction_challenge_split("mini_train", str(mini_world))
    val = get_prediction_challenge_split("mini_val", str(mini_world))
    assert len(train) > 300 and len(val) > 50
    for token in train[:: max(1, len(train) // 40)]:
        inst, sample = token.split("_")
        assert nusc.get("instance", inst)  # resolves
        future = helper.get_future_for_agent(inst, sample, 6, in_agent_frame=True)
        past = helper.get_past_for_agent(inst, sample, 1, in_agent_frame=True)
        assert future.shape == (12, 2) and len(past) >= 1
        ann = helper.get_sample_annotation(inst, sample)
        assert ann["category_name"].startswith("vehicle.")
    raw = json.loads((mini_world / "maps" / "prediction" / "prediction_scenes.json").read_text())
    assert sum(map(len, raw.values())) == len(train) + len(val)


def test_input_representation_draws_the_agent_red_at_the_centre_bottom(mini_world, nusc):
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split
    from nuscenes.prediction import PredictHelper
    from nuscenes.prediction.input_representation.agents import AgentBoxesWithFadedHistory
    from nuscenes.prediction.input_representation.combinators import Rasterizer
    from nuscenes.prediction.input_representation.interface import InputRepresentation
    from nuscenes.prediction.input_representation.static_layers import StaticLayerRasterizer

    from pipeline.devkit import apply_shims

    apply_shims()
    helper = PredictHelper(nusc)
    rep = InputRepresentation(
        StaticLayerRasterizer(helper),
        AgentBoxesWithFadedHistory(helper, seconds_of_history=1),
        Rasterizer(),
    )
    inst, sample = get_prediction_challenge_split("mini_train", str(mini_world))[0].split("_")
    img = rep.make_input_representation(inst, sample)
    assert img.shape == (500, 500, 3) and img.dtype == np.uint8
    # Default geometry: 40 m ahead, 10 m behind at 0.1 m/px -> the agent is at row 400, col 250.
    assert tuple(img[400, 250]) == (255, 0, 0)
    # The agent is on a road: drivable area (white) or lanes are drawn around it, and the
    # raster is not a blank canvas.
    assert (img.reshape(-1, 3) == 255).all(axis=1).mean() > 0.05
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 10


def test_semantic_prior_png_is_registered_and_oriented(mini_world, nusc):
    """The `map` table's PNGs load as devkit MapMasks with the right orientation (0.1 m/px,
    row 0 at the top): a Boston road point is on the mask, a block interior is not."""
    rec = next(
        m for m in nusc.map if nusc.get("log", m["log_tokens"][0])["location"] == "boston-seaport"
    )
    mask = rec["mask"]
    on = mask.is_on_mask(
        np.array([200.0, 110.0, 125.0, 300.0]), np.array([200.0, 250.0, 180.0, 300.0])
    )
    assert on.tolist() == [True, True, False, False]
