"""Anchor set cover, GT class and the state NaN policy on small synthetic inputs."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from pipeline.labelling.anchors import (
    closest_anchor,
    cover_exactly_k,
    greedy_cover,
    load_anchor_pkl,
    max_l2_distance,
    mean_l2_distance,
    read_anchors,
    save_anchors,
)
from pipeline.labelling.samples import mini_val_scenes, sanitize_state


def _futures(n: int, seed: int = 0) -> np.ndarray:
    """Constant-speed, constant-curvature futures in the agent frame ([n, 12, 2], +y forward)."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(0, 15, n)
    curv = rng.normal(0, 0.04, n)
    t = np.arange(1, 13) * 0.5
    heading = curv[:, None] * v[:, None] * t
    step = v[:, None] * 0.5
    x = np.cumsum(np.sin(heading) * step, axis=1)
    y = np.cumsum(np.cos(heading) * step, axis=1)
    return np.stack([x, y], -1).astype(np.float32)


def test_max_and_mean_distance_match_brute_force():
    a, b = _futures(17, 1), _futures(23, 2)
    brute_max = np.array([[np.linalg.norm(p - q, axis=1).max() for q in b] for p in a])
    brute_mean = np.array([[np.linalg.norm(p - q, axis=1).mean() for q in b] for p in a])
    np.testing.assert_allclose(max_l2_distance(a, b, chunk=5), brute_max, rtol=1e-5, atol=1e-4)
    np.testing.assert_allclose(mean_l2_distance(a, b, chunk=4), brute_mean, rtol=1e-5, atol=1e-4)


def test_greedy_cover_hand_case():
    # Points on a line at 0, 1, 2, 10, 11 with eps 1: {0,1,2} by 1, {10,11} by 10 (lowest index tie).
    pos = np.array([0.0, 1.0, 2.0, 10.0, 11.0])
    covers = np.abs(pos[:, None] - pos[None, :]) <= 1.0
    assert greedy_cover(covers) == [1, 3]


def test_greedy_cover_with_pinned_first_candidate():
    # Pinning 0 covers {0, 1}; the greedy then needs 2 for {2} (tie 1/2/3 -> lowest covering 2
    # uncovered... 2 covers {1,2} of which only 2 is uncovered, 3 is not within 1 of 2) and 3 for {10, 11}.
    pos = np.array([0.0, 1.0, 2.0, 10.0, 11.0])
    covers = np.abs(pos[:, None] - pos[None, :]) <= 1.0
    assert greedy_cover(covers, initial=1) == [0, 3, 1]


def test_standstill_anchor_is_pinned_and_the_cover_still_holds():
    fut = _futures(400)
    fut[:150] = 0.3 * fut[:150] / np.maximum(np.abs(fut[:150]).max(axis=(1, 2), keepdims=True), 1e-6)  # creeping
    aset = cover_exactly_k(fut, 40, seed=3)
    assert np.all(aset.anchors[0] == 0.0)
    assert aset.anchors.shape == (40, 12, 2)
    nearest = max_l2_distance(fut, aset.anchors).min(axis=1)
    assert nearest.max() <= aset.epsilon + 1e-4
    # A standing-still agent's ground-truth class is the standstill anchor, at distance 0.
    gt, d = closest_anchor(np.zeros((1, 12, 2), np.float32), aset.anchors)
    assert gt[0] == 0 and d[0] == 0.0
    plain = cover_exactly_k(fut, 40, seed=3, standstill=False)
    assert not np.any(np.all(plain.anchors == 0.0, axis=(1, 2)))


@pytest.mark.parametrize("k", [1, 7, 40, 120])
def test_set_cover_gives_exactly_k_and_covers_every_future(k):
    fut = _futures(400)
    aset = cover_exactly_k(fut, k, seed=3)
    assert aset.anchors.shape == (k, 12, 2)
    # Every training future is within epsilon of some anchor (max point-wise L2).
    nearest = max_l2_distance(fut, aset.anchors).min(axis=1)
    assert nearest.max() <= aset.epsilon + 1e-4
    assert aset.coverage_all == pytest.approx(nearest.max(), abs=1e-4)
    # Anchors are training futures and distinct.
    assert len(np.unique(aset.anchors.reshape(k, -1), axis=0)) == k


def test_set_cover_is_deterministic_and_epsilon_decreases_with_k():
    fut = _futures(300)
    a1, a2 = cover_exactly_k(fut, 30, seed=0), cover_exactly_k(fut, 30, seed=0)
    assert a1.sha256 == a2.sha256
    assert cover_exactly_k(fut, 60).epsilon <= a1.epsilon


def test_set_cover_refuses_too_few_distinct_futures():
    fut = np.repeat(_futures(5), 20, axis=0)  # 100 futures, 5 distinct
    with pytest.raises(ValueError, match="distinct training futures"):
        cover_exactly_k(fut, 6)
    assert cover_exactly_k(fut, 5).anchors.shape[0] == 5


def test_subsampled_cover_reports_coverage_of_all_futures():
    fut = _futures(600)
    aset = cover_exactly_k(fut, 20, max_cover=150)
    assert aset.n_cover_subsample == 150 and aset.n_train_futures == 600
    assert aset.coverage_all == pytest.approx(max_l2_distance(fut, aset.anchors).min(1).max(), abs=1e-4)


def test_gt_class_equals_brute_force():
    fut, anchors = _futures(50, 5), _futures(30, 6)
    cls, dist = closest_anchor(fut, anchors)
    for i in range(len(fut)):
        ade = [np.mean(np.linalg.norm(anchors[k] - fut[i], axis=1)) for k in range(len(anchors))]
        assert cls[i] == int(np.argmin(ade))
        assert dist[i] == pytest.approx(min(ade), rel=1e-5)
    assert cls.dtype == np.int16 and dist.dtype == np.float32


def test_save_read_and_pkl_roundtrip(tmp_path):
    fut = _futures(100)
    aset = cover_exactly_k(fut, 10)
    save_anchors(aset, tmp_path)
    back = read_anchors(tmp_path)
    np.testing.assert_array_equal(back.anchors, aset.anchors)
    assert back.sha256 == aset.sha256
    pkl = tmp_path / "epsilon_4.pkl"
    pkl.write_bytes(pickle.dumps([a.astype(np.float64) for a in aset.anchors]))
    off = load_anchor_pkl(pkl)
    assert off.epsilon == 4.0 and off.source == "pkl:epsilon_4.pkl" and off.k == 10
    np.testing.assert_allclose(off.anchors, aset.anchors)
    bad = tmp_path / "bad.pkl"
    bad.write_bytes(pickle.dumps([np.zeros((11, 2))]))
    with pytest.raises(ValueError, match="expected"):
        load_anchor_pkl(bad)
    # A tampered anchors.npy no longer matches its recorded hash.
    np.save(tmp_path / "anchors.npy", aset.anchors + 1)
    with pytest.raises(ValueError, match="sha256"):
        read_anchors(tmp_path)


def test_state_nan_policy():
    v, a, w, mask = sanitize_state([np.nan, 1.0, 2.0], [np.nan, np.nan, -0.5], [np.nan, 0.1, np.nan])
    np.testing.assert_array_equal(v, [0.0, 1.0, 2.0])
    np.testing.assert_array_equal(a, [0.0, 0.0, -0.5])
    np.testing.assert_allclose(w, [0.0, 0.1, 0.0])
    np.testing.assert_array_equal(mask, [7, 2, 4])
    assert mask.dtype == np.int8 and v.dtype == np.float32


def test_mini_val_scenes_seeded_fraction():
    names = [f"scene-{i:04d}" for i in range(8)]
    a, b = mini_val_scenes(names, 0), mini_val_scenes(list(reversed(names)), 0)
    assert a == b and len(a) == 2 and a <= set(names)
    assert mini_val_scenes(names[:1], 0) == set()
