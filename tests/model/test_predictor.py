"""The Python API (`model.load_predictor`): the evaluation's own predictions, seeded and
batch-invariant, calibrated with the run's temperature, in the agent and the global frame, with
the top-k's rule compliance; checkpoints that describe themselves."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from model import load_predictor
from model.checkpoint import read_checkpoint_meta
from model.evaluate import evaluate_run, read_per_sample
from model.predictor import agent_to_global
from model.train import TrainingError
from tests.fixtures.tiny_artifacts import write_tiny_artifacts

from .training.helpers import train_tiny_shift


@pytest.fixture(scope="module")
def run(tiny_artifacts, tmp_path_factory):
    """A tiny SHIFT run (HetSNGP: MC noise at evaluation) with the post-hoc temperature, and the
    predictor loaded before the run was evaluated (it fits the temperature itself)."""
    out = tmp_path_factory.mktemp("pred-run")
    train_tiny_shift(tiny_artifacts, out)
    before = load_predictor(out)
    metrics = evaluate_run(out, n_qualitative=0)
    return out, before, metrics


def test_before_evaluation_the_temperature_is_fitted_as_the_evaluation_fits_it(run):
    out, before, metrics = run
    assert before.temperature_source == "fitted on val"
    assert before.temperature == pytest.approx(metrics["posthoc_temperature"], rel=1e-6)
    after = load_predictor(out)
    assert after.temperature_source == "eval/metrics.json" and after.temperature == metrics["posthoc_temperature"]


def test_predictions_are_the_evaluations_per_sample_values(run):
    out, _, _ = run
    p = load_predictor(out)
    ds = p.dataset("test")
    pred = p.predict_dataset(ds, np.arange(len(ds)), seed=0)
    ps = read_per_sample(out / "eval" / "per_sample.parquet")
    order = np.argsort(ps["sample_idx"])
    assert np.array_equal(ps["sample_idx"][order], np.sort(pred.sample_idx.numpy()))
    mine = np.argsort(pred.sample_idx.numpy())
    assert np.array_equal(pred.top_k[mine, 0].numpy(), ps["top1"][order])
    np.testing.assert_allclose(pred.top_k_probs[mine, 0].numpy(), ps["conf"][order], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(pred.probs_raw.amax(1)[mine].numpy(), ps["conf_raw"][order], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(pred.epistemic[mine].numpy(), ps["epistemic"][order], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(pred.aleatoric[mine].numpy(), ps["aleatoric"][order], rtol=1e-4, atol=1e-6)
    # the top-1's rule compliance is the evaluation's top-1 violation, rule by rule
    checked = 0
    for r, name in enumerate(pred.rule_names):
        key = f"viol_top1/{name}"
        if key in ps:
            checked += 1
            known = pred.rule_known[mine, r].numpy()
            violates = ~pred.top_k_compliance[mine, r, 0].numpy()
            assert np.array_equal(violates[known], ps[key][order][known].astype(bool)), name
    assert checked == len(pred.rule_names) > 0


def test_seeded_and_independent_of_the_batch(run):
    out, _, _ = run
    p = load_predictor(out)
    ds = p.dataset("test")
    rows = np.arange(len(ds))
    whole = p.predict_dataset(ds, rows, seed=3)
    halves = [p.predict_dataset(ds, part, seed=3) for part in (rows[::2], rows[1::2])]
    back = p.predict_dataset(ds, rows[::-1], seed=3)
    torch.testing.assert_close(halves[0].probs, whole.probs[::2], rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(halves[1].probs, whole.probs[1::2], rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(back.probs.flip(0), whole.probs, rtol=1e-5, atol=1e-7)
    assert torch.equal(p.predict_dataset(ds, rows, seed=3).probs, whole.probs)
    assert not torch.allclose(p.predict_dataset(ds, rows, seed=4).probs_raw, whole.probs_raw)  # MC noise is seeded
    assert torch.allclose(whole.probs.sum(1), torch.ones(len(rows)), atol=1e-5)
    assert torch.all(whole.top_k_probs[:, :-1] >= whole.top_k_probs[:, 1:])
    torch.testing.assert_close(whole.trajectories, p.anchors[whole.top_k])


def test_the_global_frame_is_the_devkits():
    from nuscenes.prediction.helper import convert_local_coords_to_global
    from pyquaternion import Quaternion

    rng = np.random.default_rng(0)
    pts = rng.normal(0, 20, (5, 3, 12, 2))
    pose = np.c_[rng.normal(0, 500, (5, 2)), [-3.0, -0.4, 0.0, 1.2, 3.1]]
    got = agent_to_global(torch.from_numpy(pts), torch.from_numpy(pose)).numpy()
    for b in range(5):
        q = Quaternion(axis=[0, 0, 1], angle=pose[b, 2])
        for j in range(3):
            want = convert_local_coords_to_global(pts[b, j], (pose[b, 0], pose[b, 1], 0.0), tuple(q))
            np.testing.assert_allclose(got[b, j], want, atol=1e-9)


def test_predict_dataset_places_the_anchors_at_the_samples_pose(run):
    out, _, _ = run
    p = load_predictor(out)
    ds = p.dataset("test")
    pred = p.predict_dataset(ds, [0, 1], top_k=3)
    assert pred.trajectories.shape == (2, 3, 12, 2) and pred.trajectories_global.shape == (2, 3, 12, 2)
    # the agent is at its pose: a trajectory's distance from the pose is its distance from the origin
    import pyarrow.parquet as pq

    t = pq.read_table(ds.root / "samples.parquet", columns=["sample_idx", "x", "y"]).to_pydict()
    where = {si: (x, y) for si, x, y in zip(t["sample_idx"], t["x"], t["y"], strict=True)}
    for b, si in enumerate(pred.sample_idx.tolist()):
        d_global = np.linalg.norm(pred.trajectories_global[b].numpy() - np.array(where[si]), axis=-1)
        np.testing.assert_allclose(d_global, np.linalg.norm(pred.trajectories[b].numpy(), axis=-1), atol=1e-4)


def test_checkpoints_describe_themselves_and_load_weights_only(run, tiny_artifacts):
    out, _, _ = run
    best = out / "stage2" / "best.pt"
    torch.load(best, weights_only=True)  # the whole file, no pickled objects
    meta = read_checkpoint_meta(best)
    manifest = json.loads((tiny_artifacts / "manifest.json").read_text())
    assert meta["num_anchors"] == manifest["anchors"]["K"]
    assert meta["anchors_sha256"] == manifest["anchors"]["sha256"]
    assert meta["dataset_id"] == manifest["dataset_id"]
    assert meta["config"] == json.loads((out / "config.json").read_text())
    assert meta["versions"]["torch"] == torch.__version__.split("+")[0] or meta["versions"]["torch"] == torch.__version__


def test_other_anchors_are_refused_in_one_line(run, tmp_path):
    out, _, _ = run
    other = write_tiny_artifacts(tmp_path / "other", seed=5, K=6)
    anchors = np.load(other / "anchors.npy")
    np.save(other / "anchors.npy", anchors + 1.0)  # same K, other anchors
    m = json.loads((other / "manifest.json").read_text())
    import hashlib

    m["anchors"]["sha256"] = hashlib.sha256(np.ascontiguousarray(anchors + 1.0, dtype=np.float32).tobytes()).hexdigest()
    (other / "manifest.json").write_text(json.dumps(m))
    aj = json.loads((other / "anchors.json").read_text())
    aj["sha256"] = m["anchors"]["sha256"]
    (other / "anchors.json").write_text(json.dumps(aj))
    with pytest.raises(TrainingError, match="other anchors than"):
        load_predictor(out, artifacts=other)


def test_dataset_rules_none_is_every_rule_and_empty_is_none(run):
    """``rules=None`` (the default) loads every rule of the run's artifacts, ``()`` none (what
    ``export`` asks for), a list just those; the samples and their predictions are the same."""
    out, _, _ = run
    p = load_predictor(out)
    assert len(p.rule_names) > 1
    every, none, one = p.dataset("test"), p.dataset("test", rules=()), p.dataset("test", rules=[p.rule_names[0]])
    assert list(every.rule_names) == list(p.rule_names) and list(one.rule_names) == [p.rule_names[0]]
    assert list(none.rule_names) == []
    rows = np.arange(len(every))
    assert np.array_equal(every.sample_idx, none.sample_idx)
    with_rules, without = p.predict_dataset(every, rows, seed=0), p.predict_dataset(none, rows, seed=0)
    assert without.top_k_compliance is None and without.rule_names == ()
    assert with_rules.top_k_compliance is not None
    assert torch.equal(with_rules.probs, without.probs) and torch.equal(with_rules.top_k, without.top_k)


def test_bad_arguments(run):
    out, _, _ = run
    p = load_predictor(out, temperature=2.0)
    assert p.temperature == 2.0 and p.temperature_source == "given"
    with pytest.raises(ValueError, match="top_k"):
        p.predict(p.dataset("test").batch([0]), top_k=0)
    with pytest.raises(ValueError, match="temperature"):
        load_predictor(out, temperature=0.0)


def test_rows_must_be_integers_in_range(run):
    out, _, _ = run
    p = load_predictor(out)
    ds = p.dataset("test")
    for rows, why in (([], "no rows"), ([1.5], "integers"), ([True, False], "integers"), ([-1], "must be in"),
                      ([len(ds)], "must be in")):
        with pytest.raises(ValueError, match=why):
            p.predict_dataset(ds, rows)
    with pytest.raises(ValueError, match="no sample"):
        p.predict_arrays(np.zeros((0, 16, 16, 3), np.uint8), np.zeros((0, 3), np.float32))


def test_the_temperature_of_an_evaluation_with_another_seed(run, tmp_path):
    """A run evaluated with --seed 3: the predictor takes that evaluation's temperature by default,
    and eval_seed=0 fits the seed-0 one (what `evaluate --seed 0` would)."""
    import shutil

    out, _, metrics = run
    copy = tmp_path / "run3"
    shutil.copytree(out, copy)
    m3 = evaluate_run(copy, n_qualitative=0, seed=3)
    p = load_predictor(copy)
    assert p.temperature == m3["posthoc_temperature"] and p.temperature_source == "eval/metrics.json"
    p0 = load_predictor(copy, eval_seed=0)
    assert p0.temperature_source == "fitted on val"
    assert p0.temperature == pytest.approx(metrics["posthoc_temperature"], rel=1e-6)
