"""Context building: frame parity with the devkit, paths and footprints, plain constructors, and
the devkit-backed ContextBuilder on the mini world."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from nuscenes.eval.common.utils import quaternion_yaw
from nuscenes.prediction.helper import (
    convert_global_coords_to_local,
    convert_local_coords_to_global,
)
from pyquaternion import Quaternion

from pipeline.rulekit import geometry as geo
from pipeline.rulekit.context import build_from_parts, make_agents, make_target, yaw_from_quaternion
from pipeline.rulekit.mapindex import map_index_from_geoms


@pytest.mark.parametrize("yaw", [0.0, 0.4, math.pi / 2, 2.9, -0.7, -math.pi + 0.01])
def test_local_to_global_matches_devkit(yaw):
    rng = np.random.default_rng(1)
    q = Quaternion(axis=[0, 0, 1], angle=yaw) * Quaternion(axis=[1, 0, 0], angle=0.01)  # slight roll
    assert yaw_from_quaternion(q.elements) == pytest.approx(quaternion_yaw(q), abs=1e-9)
    t = (123.4, -56.7, 1.0)
    local = rng.normal(scale=20, size=(12, 2))
    ours = geo.local_to_global(local[None], np.array(t[:2]), yaw_from_quaternion(q.elements))[0]
    np.testing.assert_allclose(ours, convert_local_coords_to_global(local, t, tuple(q.elements)), atol=1e-9)
    back = geo.global_to_local(ours, np.array(t[:2]), yaw_from_quaternion(q.elements))
    np.testing.assert_allclose(back, convert_global_coords_to_local(ours, t, tuple(q.elements)), atol=1e-9)


def _ctx(anchors, yaw=0.3, size=(2.0, 4.5, 1.6)):
    m = map_index_from_geoms("boston-seaport", {})
    target = make_target("i", "s", "vehicle.car", [10.0, 20.0], yaw, size)
    none = make_agents([], [], np.zeros((0, 2)), np.zeros(0), np.zeros((0, 3)))
    return build_from_parts("boston-seaport", m, target, none, np.asarray(anchors, dtype=float))


def test_paths_and_footprints_of_straight_anchors_are_exact():
    t = np.arange(1, 13) * 0.5
    anchors = np.stack([np.stack([np.zeros(12), v * t], 1) for v in (0.0, 2.0, 10.0)])
    ctx = _ctx(anchors)
    assert ctx.paths.shape == (3,) and ctx.footprints.shape == (3,)
    np.testing.assert_allclose(shapely.get_coordinates(ctx.paths[2])[0], ctx.agent.xy)
    assert shapely.length(ctx.paths).tolist() == pytest.approx([0.0, 12.0, 60.0])
    # Straight motion: the swept area is exactly (L + distance) × W, and contains the current box.
    assert shapely.area(ctx.footprints).tolist() == pytest.approx([4.5 * 2, 16.5 * 2, 64.5 * 2])
    assert (shapely.area(shapely.difference(ctx.agent.box, ctx.footprints)) < 1e-9).all()
    # +y forward: the path heads along the agent's yaw.
    end = ctx.anchors_global[2, -1] - ctx.agent.xy
    assert math.atan2(end[1], end[0]) == pytest.approx(0.3)


def test_footprint_covers_the_box_at_every_pose_on_a_curve():
    t = np.arange(1, 13) * 0.5
    v, w = 8.0, 0.25
    anchors = np.stack([(v / w) * (np.cos(w * t) - 1), (v / w) * np.sin(w * t)], 1)[None]
    ctx = _ctx(anchors)
    pts = geo.path_points(ctx)[0]
    tangent = 0.3 + w * np.r_[0.0, t]  # the box's true heading along the arc
    boxes = geo.box_polygons(pts, tangent, np.tile([[2.0, 4.5, 1.6]], (len(pts), 1)))
    # Each box is covered up to the documented chord slack (step angle × L/4 = 0.14 m here).
    assert shapely.covers(shapely.buffer(ctx.footprints[0], 0.15), boxes).all()
    assert not shapely.covers(shapely.buffer(ctx.footprints[0], 0.05), boxes).all()
    assert shapely.is_valid(ctx.footprints).all()


def test_reversal_footprint_is_valid_and_covers_the_path():
    t = np.arange(1, 13) * 0.5
    anchors = np.stack([np.zeros(12), 3 * t - t**2], 1)[None]  # forward then back
    ctx = _ctx(anchors)
    assert shapely.is_valid(ctx.footprints[0])
    assert shapely.covers(ctx.footprints[0], ctx.paths[0])


def test_agents_speeds_and_masks_from_history():
    a = make_agents(
        ["car", "ped", "bike", "cone"],
        ["vehicle.car", "human.pedestrian.adult", "vehicle.bicycle", "movable_object.trafficcone"],
        [[0, 0], [5, 5], [9, 9], [1, 1]], [0, 0, 0, 0], [[2, 4, 1.5], [0.6, 0.6, 1.7], [0.6, 1.8, 1.5], [0.3, 0.3, 1]],
        history_xy=np.array([[[0, 0], [-3, -4], [-6, -8]], [[5, 5], [5, 5], [5, 5]],
                             [[9, 9], [np.nan, np.nan], [np.nan, np.nan]], [[1, 1], [1, 1], [np.nan, np.nan]]]),
    )
    np.testing.assert_allclose(a.speed[[0, 1, 3]], [10.0, 0.0, 0.0])
    assert np.isnan(a.speed[2])
    assert a.is_vehicle.tolist() == [True, False, False, False]
    assert a.is_pedestrian.tolist() == [False, True, False, False]
    assert a.is_cyclist.tolist() == [False, False, True, False]
    assert a.is_static.tolist() == [False, False, False, True]
    assert a.is_stationary.tolist() == [False, True, False, True]  # NaN speed is not "stationary"
    assert shapely.area(a.boxes).tolist() == pytest.approx([8.0, 0.36, 1.08, 0.09])


def test_bad_anchor_shape_rejected():
    with pytest.raises(ValueError, match=r"\[K, T, 2\]"):
        _ctx(np.zeros((3, 12)))


# ----------------------------------------------------------------------------- mini world


@pytest.fixture(scope="session")
def world(request, tmp_path_factory):
    """The shared ``mini_world`` fixture; until it is registered, a mini world generated here."""
    try:
        return request.getfixturevalue("mini_world")
    except pytest.FixtureLookupError:
        from pipeline.world.generate import generate_world

        out = tmp_path_factory.mktemp("rulekit_world") / "mini"
        generate_world(out, preset="mini", seed=0, workers=1)
        return out


def _dataroot(world):
    if isinstance(world, str | __import__("os").PathLike):
        return str(world)
    for attr in ("dataroot", "root", "path"):
        if hasattr(world, attr):
            return str(getattr(world, attr))
    return str(world)


def test_context_builder_on_mini_world(world):
    from nuscenes import NuScenes
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split
    from nuscenes.prediction import PredictHelper

    from pipeline.rulekit.context import ContextBuilder
    from pipeline.rulekit.execute import label_sample
    from pipeline.rulekit.loader import load_rules

    dataroot = _dataroot(world)
    nusc = NuScenes("v1.0-mini", dataroot=dataroot, verbose=False)
    helper = PredictHelper(nusc)
    builder = ContextBuilder(nusc, helper)
    rules = load_rules()
    tokens = get_prediction_challenge_split("mini_train", dataroot=dataroot)[:40]
    assert tokens
    on_road = []
    for tok in tokens:
        inst, sample = tok.split("_")
        fut_local = helper.get_future_for_agent(inst, sample, 6, in_agent_frame=True)
        fut_global = helper.get_future_for_agent(inst, sample, 6, in_agent_frame=False)
        anchors = np.stack([fut_local, fut_local * 0.5, np.zeros_like(fut_local)])
        ctx = builder.build(inst, sample, anchors)
        # End-to-end frame parity with the devkit on real annotations.
        np.testing.assert_allclose(ctx.anchors_global[0], fut_global, atol=1e-6)
        anns = helper.get_annotations_for_sample(sample)
        assert len(ctx.agents) == len(anns) - 1 and inst not in set(ctx.agents.instance_tokens)
        assert ctx.location == helper.get_map_name_from_sample_token(sample)
        # Speeds: the same backward difference as the devkit's velocity.
        for i in range(min(5, len(ctx.agents))):
            dv = helper.get_velocity_for_agent(ctx.agents.instance_tokens[i], sample)
            if np.isfinite(dv) and np.isfinite(ctx.agents.speed[i]):
                assert ctx.agents.speed[i] == pytest.approx(dv, abs=1e-6)
        labels = label_sample(rules, ctx)
        assert all(v.shape == (3,) and v.dtype == bool for v in labels.values())
        on_road.append(labels["drivable_area"][0])
    # Ground-truth futures of simulated vehicles that follow lanes stay on the road.
    assert np.mean(on_road) >= 0.9


def test_red_light_inference_tracks_hidden_phases(world):
    """Inferred red agrees with the world's hidden phases far above chance (bench for numbers)."""
    import json

    from nuscenes import NuScenes
    from nuscenes.prediction import PredictHelper

    from pipeline.rulekit import signals
    from pipeline.rulekit.context import ContextBuilder

    dataroot = _dataroot(world)
    phases = json.loads((__import__("pathlib").Path(dataroot) / "shift_world" / "signal_phases.json").read_text())
    nusc = NuScenes("v1.0-mini", dataroot=dataroot, verbose=False)
    builder = ContextBuilder(nusc, PredictHelper(nusc))
    tp = fp = fn = 0
    for sample in nusc.sample[::2]:
        st = sample["token"]
        if st not in phases:
            continue
        m = builder.map_index(builder.location(st))
        est = signals.infer_red_lights(m, signals.Observed.from_agents(builder.sample_agents(st)[0]))
        for n, j in enumerate(est.lines):
            hidden = [phases[st].get(t) for t in m["stop_line"].records[j]["traffic_light_tokens"]]
            red = "red" in hidden
            tp += int(est.red[n] and red)
            fp += int(est.red[n] and not red)
            fn += int(not est.red[n] and red)
    assert tp + fp > 20, "the inference never fires on the mini world"
    assert tp / (tp + fp) > 0.6  # precision (bench: ~0.76 on the mini world; base rate of red ~0.57)
    assert tp / (tp + fn) > 0.1  # recall over all approaches, observable or not (bench: ~0.2)
