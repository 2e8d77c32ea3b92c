"""model.stats on data whose intervals can be checked by hand."""

import math

import numpy as np
import pytest
import torch

from model import stats as st


def test_t_interval_by_hand():
    # mean 2, sd 1, n 3: half-width t_{.975, 2} / sqrt(3) = 4.302653 / 1.732051 = 2.484138
    iv = st.t_interval([1.0, 2.0, 3.0])
    assert iv.estimate == 2.0 and iv.n == 3
    assert iv.low == pytest.approx(2 - 2.484138, abs=1e-6) and iv.high == pytest.approx(2 + 2.484138, abs=1e-6)


def test_resolution_flag_and_half_width():
    assert not st.t_interval([1.0, 2.0, 3.0]).resolved  # [-0.484, 4.484] contains 0
    iv = st.t_interval([1.0, 1.1, 0.9])  # mean 1, sd 0.1: half-width 4.302653 * 0.1 / sqrt(3) = 0.248414
    assert iv.resolved and iv.half_width == pytest.approx(0.248414, abs=1e-6)
    assert iv.relative_half_width(10.0) == pytest.approx(0.0248414, abs=1e-7)
    assert not st.t_interval([-1.0, 1.0]).resolved
    one = st.t_interval([0.5])  # a single seed has no interval and resolves nothing
    assert one.estimate == 0.5 and math.isnan(one.low) and not one.resolved


def test_paired_seeds_resolve_what_unpaired_cannot():
    """Seeds move both models together (between-seed sd 1); the model is better by 0.1 with
    per-seed noise 0.01: pairing removes the shared part, Welch's interval cannot."""
    ref = np.array([10.0, 11.0, 9.0, 10.5, 9.5])
    model = ref - 0.1 + np.array([0.01, -0.01, 0.0, 0.005, -0.005])
    paired = st.paired_seed_interval(model, ref)
    unpaired = st.unpaired_seed_interval(model, ref)
    d = model - ref
    hw = 2.776445 * d.std(ddof=1) / math.sqrt(5)  # t_{.975, 4} = 2.776445
    assert paired.estimate == pytest.approx(-0.1) and paired.half_width == pytest.approx(hw, rel=1e-5)
    assert paired.resolved and paired.high < 0
    assert unpaired.estimate == pytest.approx(-0.1) and not unpaired.resolved
    assert unpaired.half_width > 10 * paired.half_width
    with pytest.raises(ValueError):
        st.paired_seed_interval([1.0, 2.0], [1.0])


def test_bootstrap_counts_are_reproducible_resamples():
    c = st.bootstrap_counts(7, reps=50, seed=3)
    assert c.shape == (50, 7) and (c.sum(1) == 7).all()
    assert np.array_equal(c, st.bootstrap_counts(7, reps=50, seed=3))
    assert not np.array_equal(c, st.bootstrap_counts(7, reps=50, seed=4))
    # clusters: whole scenes are drawn, as many as there are
    scenes = np.array(["a", "a", "a", "b", "c", "c"])
    cc = st.bootstrap_counts(6, reps=200, seed=0, clusters=scenes)
    assert (cc[:, 0] == cc[:, 1]).all() and (cc[:, 1] == cc[:, 2]).all() and (cc[:, 4] == cc[:, 5]).all()
    per_scene = np.stack([cc[:, 0], cc[:, 3], cc[:, 4]], 1)
    assert (per_scene.sum(1) == 3).all()


def test_paired_bootstrap_matches_an_explicit_loop():
    rng = np.random.default_rng(0)
    n, reps = 40, 300
    ref = [{"x": rng.normal(5, 1, n)} for _ in range(2)]
    model = [{"x": r["x"] - 0.2 + rng.normal(0, 0.3, n)} for r in ref]
    iv = st.paired_bootstrap(model, ref, st.mean_statistic("x"), reps=reps, seed=7)
    # by hand: the same index draws (bootstrap_counts' generator), mean difference per seed, averaged
    idx = np.random.default_rng(7).integers(0, n, size=(reps, n))
    diffs = np.mean([(m["x"][idx] - r["x"][idx]).mean(1) for m, r in zip(model, ref, strict=True)], 0)
    lo, hi = np.quantile(diffs, [0.025, 0.975])
    assert iv.low == pytest.approx(lo, abs=1e-12) and iv.high == pytest.approx(hi, abs=1e-12)
    est = np.mean([(m["x"] - r["x"]).mean() for m, r in zip(model, ref, strict=True)])
    assert iv.estimate == pytest.approx(est, abs=1e-12)


def test_paired_bootstrap_constant_and_symmetric_differences():
    n = 30
    ref = [{"x": np.linspace(0, 10, n)}]
    shifted = [{"x": ref[0]["x"] + 0.5}]  # every sample 0.5 worse: the interval is exactly [0.5, 0.5]
    iv = st.paired_bootstrap(shifted, ref, st.mean_statistic("x"), reps=200)
    assert iv.low == pytest.approx(0.5) and iv.high == pytest.approx(0.5) and iv.resolved
    signs = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)  # +-1 differences, mean 0: not resolved
    iv = st.paired_bootstrap([{"x": ref[0]["x"] + signs}], ref, st.mean_statistic("x"), reps=500)
    assert iv.estimate == pytest.approx(0.0, abs=1e-12) and iv.low < 0 < iv.high and not iv.resolved
    # half-width about 1.96 * sd / sqrt(n) = 1.96 / sqrt(30) = 0.358
    assert iv.half_width == pytest.approx(1.96 / math.sqrt(n), rel=0.15)


def test_paired_beats_unpaired_on_samples():
    """Sample difficulty (sd 5.7) is shared by both models: the paired bootstrap interval of a
    0.3 improvement excludes 0; Welch's interval over the same samples, unpaired, does not."""
    rng = np.random.default_rng(1)
    n = 500
    hard = rng.gamma(2.0, 4.0, n)
    ref = [{"x": hard + rng.normal(0, 0.2, n)}]
    model = [{"x": hard - 0.3 + rng.normal(0, 0.2, n)}]
    iv = st.paired_bootstrap(model, ref, st.mean_statistic("x"), reps=1000)
    assert iv.resolved and iv.high < 0
    unpaired = st.unpaired_seed_interval(model[0]["x"], ref[0]["x"])  # samples as independent units
    assert not unpaired.resolved


def test_scene_bootstrap_is_wider_when_scenes_are_correlated():
    rng = np.random.default_rng(2)
    scenes = np.repeat(np.arange(20), 25)
    effect = rng.normal(0, 1.0, 20)[scenes]  # the difference varies by scene
    ref = [{"x": np.zeros(500)}]
    model = [{"x": effect + rng.normal(0, 0.1, 500)}]
    by_sample = st.paired_bootstrap(model, ref, st.mean_statistic("x"), reps=1000)
    by_scene = st.paired_bootstrap(model, ref, st.mean_statistic("x"), reps=1000, clusters=scenes)
    assert by_scene.half_width > 3 * by_sample.half_width
    assert "scenes" in by_scene.method and "samples" in by_sample.method


def test_ece_statistic_equals_the_metric():
    from model.metrics import ECE

    rng = np.random.default_rng(3)
    probs = torch.softmax(torch.tensor(rng.normal(0, 2, (200, 6))), -1)
    y = torch.tensor(rng.integers(0, 6, 200))
    m = ECE(15)
    m.update(probs, y)
    conf = probs.max(1).values.numpy()
    correct = (probs.argmax(1) == y).double().numpy()
    got = st.ece_statistic()(np.ones((1, 200)), {"conf": conf, "correct": correct})[0]
    assert got == pytest.approx(m.compute()["ECE"], abs=1e-12)
    # weights: a resample counting sample i twice is the ECE of the data with i duplicated
    w = np.ones(200)
    w[:10] = 2
    dup = ECE(15)
    dup.update(torch.cat([probs, probs[:10]]), torch.cat([y, y[:10]]))
    assert st.ece_statistic()(w[None], {"conf": conf, "correct": correct})[0] == pytest.approx(
        dup.compute()["ECE"], abs=1e-12)


def test_ece_statistic_bins_float32_edges_like_the_metric():
    """Confidences that are bin edges in float32 (0.2, 0.6, 1/15) go where model.metrics.ECE
    puts them (right-closed bins in the confidence's dtype)."""
    from model.metrics import ECE

    conf = np.array([0.2, 0.6, 1 / 15, 0.6000001, 1.0, 0.95], dtype=np.float32)
    correct = np.array([1.0, 0.0, 1.0, 1.0, 1.0, 0.0])
    k = 20  # probabilities whose max is conf (the rest spread evenly over 19 other anchors)
    probs = np.stack([np.r_[c, np.full(k - 1, (1 - c) / (k - 1))] for c in conf]).astype(np.float32)
    y = torch.tensor(np.where(correct > 0, 0, 1))
    m = ECE(15)
    m.update(torch.from_numpy(probs), y)
    assert np.array_equal(probs.max(1), conf) and (probs.argmax(1) == 0).all()
    got = st.ece_statistic()(np.ones((1, len(conf))), {"conf": probs.max(1), "correct": correct})[0]
    assert got == pytest.approx(m.compute()["ECE"], abs=1e-12)


def test_detectable_difference_is_the_larger_relative_half_width():
    a = st.Interval(0.0, -0.1, 0.1, 5, "a")
    b = st.Interval(0.0, -0.3, 0.1, 5, "b")
    assert st.detectable_difference([a, b], 4.0) == pytest.approx(0.05)
    assert math.isnan(st.detectable_difference([st.Interval(0, math.nan, math.nan, 1, "x")], 1.0))
