"""Behaviour invariants of the mini world's traffic, measured from the tables (pipeline.world.checks)."""

from __future__ import annotations

import json

import pytest

from pipeline.world import VIOLATION_KINDS
from pipeline.world.checks import check_world
from tests.fixtures.worlds import MINI_VERSION


@pytest.fixture(scope="module")
def report(mini_world):
    return check_world(mini_world, MINI_VERSION)


def test_no_overlapping_vehicle_boxes(report):
    assert report["overlaps"] == 0, report["overlap_examples"]


def test_vehicles_stop_at_stop_signs_unless_recorded_rolling(report):
    st = report["stop_sign"]
    assert st["passes"] >= 4
    assert st["not_stopped"] == 0, st["examples"]
    assert st["stopped"] + st["rolling_recorded"] == st["passes"]
    # Stopped with the box front just before the line polygon, not on it.
    assert all(0.0 < g < 1.5 for g in st["stop_gaps_m"]), st["stop_gaps_m"]


def test_no_vehicle_in_a_crossing_a_pedestrian_is_on(report):
    # The situation is exercised: pedestrians are on crossings with vehicles close by.
    assert report["crossing_occupied_vehicle_near"] >= 20
    assert report["crossing_conflicts"] == 0, report["crossing_examples"]


def test_right_hand_in_boston_left_hand_in_singapore(report):
    side = report["lane_side"]
    assert side["boston"]["right"] > 100 and side["boston"]["left"] == 0
    assert side["singapore"]["left"] > 100 and side["singapore"]["right"] == 0


def test_side_files_reference_the_tables(mini_world):
    from nuscenes import NuScenes
    from nuscenes.map_expansion.map_api import NuScenesMap

    nusc = NuScenes(MINI_VERSION, dataroot=str(mini_world), verbose=False)
    side = mini_world / "shift_world"
    world = json.loads((side / "world.json").read_text())
    assert world["preset"] == "mini" and world["seed"] == 0 and len(world["scenes"]) == 10
    assert {s["name"] for s in world["scenes"]} == {s["name"] for s in nusc.scene}
    assert (
        world["drive_side"]["boston-seaport"] == "right"
        and world["drive_side"]["singapore-onenorth"] == "left"
    )
    violations = json.loads((side / "violations.json").read_text())
    names = {s["name"] for s in nusc.scene}
    for v in violations:
        assert v["kind"] in VIOLATION_KINDS and v["scene"] in names
        assert nusc.get("instance", v["instance_token"])
        for s in v["sample_tokens"]:
            assert nusc.get("sample", s)
            nusc.get(
                "sample_annotation",
                nusc.field2token("sample_annotation", "instance_token", v["instance_token"])[0],
            )
    phases = json.loads((side / "signal_phases.json").read_text())
    lights = {
        loc: {t["token"] for t in NuScenesMap(str(mini_world), loc).traffic_light}
        for loc in ("boston-seaport", "singapore-onenorth", "singapore-hollandvillage")
    }
    all_lights = set().union(*lights.values())
    assert phases
    states = set()
    for sample, per_light in phases.items():
        assert nusc.get("sample", sample)
        assert set(per_light) <= all_lights
        states |= set(per_light.values())
    assert states == {"green", "amber", "red"}
    # Boston samples carry all 20 Boston lights.
    boston = [
        s for s in nusc.scene if nusc.get("log", s["log_token"])["location"] == "boston-seaport"
    ]
    assert set(phases[boston[0]["first_sample_token"]]) == lights["boston-seaport"]


def test_signalised_entries_agree_with_hidden_phases(mini_world):
    """A vehicle reaching a TRAFFIC_LIGHT stop line had green or amber just before,
    unless a red-light / late-amber violation was recorded for it (the phases are hidden from
    the tables; the side file is the ground truth the red-light rule is measured against)."""
    from nuscenes import NuScenes

    from pipeline.world.checks import signal_passes

    nusc = NuScenes(MINI_VERSION, dataroot=str(mini_world), verbose=False)
    res = signal_passes(nusc, mini_world)
    assert res["green"] >= 5
    assert res["red"] == 0, res["examples"]


def test_summary_reads_the_world_back_through_the_devkit(mini_world):
    from pipeline.world.summary import format_summary, summarize_world

    s = summarize_world(mini_world)
    assert s["version"] == "v1.0-mini" and s["scenes"] == 10 and s["samples"] == 400
    assert s["scenes_per_city"] == {"boston": 5, "singapore": 5}
    world = json.loads((mini_world / "shift_world" / "world.json").read_text())
    assert s["annotations"] == world["counts"]["annotations"]
    assert (
        sum(sum(c.values()) for c in s["prediction_tokens"].values())
        == world["counts"]["prediction_tokens"]
    )
    assert set(s["prediction_tokens"]) == {"mini_train", "mini_val"}
    text = format_summary(s)
    assert "mini_train" in text and "violations recorded" in text
