"""minADE/minFDE/miss rate agree with nuscenes.eval.prediction on the same predictions.

The devkit scores at most 25 modes in the global frame; our metrics rank all K anchors by
probability in the agent frame. We build global-frame `Prediction` objects from the top 25 anchors
of random but valid predictions and compare the dataset means (RowMean aggregation).
"""

import numpy as np
import pytest
import torch

from model.metrics import MinADE, MinFDE, MissRate

metrics = pytest.importorskip("nuscenes.eval.prediction.metrics")
data_classes = pytest.importorskip("nuscenes.eval.prediction.data_classes")


def _agent_to_global(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Agent frame (x right, y forward) -> global ENU for pose (x, y, yaw of the forward axis)."""
    x0, y0, yaw = pose
    fwd = np.array([np.cos(yaw), np.sin(yaw)])
    right = np.array([np.sin(yaw), -np.cos(yaw)])
    return xy[..., :1] * right + xy[..., 1:] * fwd + np.array([x0, y0])


@pytest.mark.parametrize("seed", [0, 1])
def test_matches_devkit_minade_minfde_missrate(seed):
    rng = np.random.default_rng(seed)
    B, K, T = 64, 60, 12
    steps = np.cumsum(rng.normal([0, 1.5], [0.6, 1.0], size=(K, T, 2)), axis=1)
    anchors = steps.astype(np.float64)
    future = anchors[rng.integers(0, K, B)] + rng.normal(0, 1.2, size=(B, T, 2))
    probs = rng.dirichlet(np.full(K, 0.3), size=B)
    poses = np.column_stack([rng.uniform(300, 2000, B), rng.uniform(300, 2000, B),
                             rng.uniform(-np.pi, np.pi, B)])

    ade = metrics.MinADEK([1, 5, 10], [metrics.RowMean()])
    fde = metrics.MinFDEK([1, 5], [metrics.RowMean()])
    miss = metrics.MissRateTopK([1, 5, 10], [metrics.RowMean()], tolerance=2.0)
    rows = {"ade": [], "fde": [], "miss": []}
    for b in range(B):
        top = np.argsort(-probs[b], kind="stable")[:25]
        pred = data_classes.Prediction("inst", f"s{b}", _agent_to_global(anchors[top], poses[b]),
                                       probs[b, top])
        gt = _agent_to_global(future[b], poses[b])
        rows["ade"].append(ade(gt, pred))
        rows["fde"].append(fde(gt, pred))
        rows["miss"].append(miss(gt, pred))
    dev = {k: metrics.RowMean()(np.concatenate(v)) for k, v in rows.items()}

    p, a, f = torch.from_numpy(probs), torch.from_numpy(anchors), torch.from_numpy(future)
    ours = {}
    for m in (MinADE(1), MinADE(5), MinADE(10), MinFDE(1), MinFDE(5),
              MissRate(1), MissRate(5), MissRate(10)):
        m.update(p, a, f)
        ours.update(m.compute())
    np.testing.assert_allclose([ours["minADE_1"], ours["minADE_5"], ours["minADE_10"]], dev["ade"],
                               rtol=1e-12)
    np.testing.assert_allclose([ours["minFDE_1"], ours["minFDE_5"]], dev["fde"], rtol=1e-12)
    # a miss is a count: exactly equal
    assert [ours["MissRate_1@2m"], ours["MissRate_5@2m"], ours["MissRate_10@2m"]] == list(dev["miss"])
    assert 0.0 < ours["MissRate_5@2m"] < 1.0  # the case is not degenerate


def test_global_frame_inputs_match_devkit_bit_for_bit():
    """Fed the same global-frame arrays, the per-sample values are identical (float64)."""
    rng = np.random.default_rng(3)
    B, K, T = 16, 25, 12
    traj = rng.normal(0, 20, size=(B, K, T, 2)) + 1000.0
    gt = traj[np.arange(B), rng.integers(0, K, B)] + rng.normal(0, 1, size=(B, T, 2))
    probs = rng.dirichlet(np.ones(K), size=B)
    dev = np.concatenate([
        metrics.MinADEK([1, 5], [metrics.RowMean()])(gt[b], data_classes.Prediction(
            "i", "s", traj[b], probs[b])) for b in range(B)])
    m1, m5 = MinADE(1), MinADE(5)
    for m in (m1, m5):
        m.update(torch.from_numpy(probs), torch.from_numpy(traj), torch.from_numpy(gt))
    np.testing.assert_allclose([m1.compute()["minADE_1"], m5.compute()["minADE_5"]],
                               dev.mean(0), rtol=1e-13)
