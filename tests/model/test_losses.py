"""Stage losses: categorical NLL, independent Bernoulli rule likelihood vs the reference's coupled one."""

import numpy as np
import pytest
import torch

from model.losses import anchor_nll, coupled_rule_bce, rule_bce, unify_rule_labels


def test_anchor_nll_is_minus_log_p():
    logits = torch.tensor([[2.0, 0.0, -1.0], [0.0, 0.0, 0.0]], dtype=torch.float64)
    y = torch.tensor([0, 2])
    p = torch.softmax(logits, -1)
    assert float(anchor_nll(logits, y)) == pytest.approx(float(-(p[0, 0].log() + p[1, 2].log()) / 2), abs=1e-12)


def test_rule_bce_sums_over_anchors_and_averages_over_batch():
    rng = np.random.default_rng(0)
    z = rng.normal(size=(4, 5))
    y = rng.random((4, 5)) > 0.5
    q = 1 / (1 + np.exp(-z))
    ref = -(y * np.log(q) + (1 - y) * np.log(1 - q)).sum(1).mean()
    got = rule_bce(torch.from_numpy(z), torch.from_numpy(y))
    assert float(got) == pytest.approx(ref, abs=1e-12)
    # [B, R, K] labels are unified by AND; a mask drops unlabelled samples from the mean
    y3 = torch.stack([torch.from_numpy(y), torch.ones(4, 5, dtype=torch.bool)], 1)
    assert float(rule_bce(torch.from_numpy(z), y3)) == pytest.approx(ref, abs=1e-12)
    mask = torch.tensor([True, True, False, True])
    per = -(y * np.log(q) + (1 - y) * np.log(1 - q)).sum(1)
    assert float(rule_bce(torch.from_numpy(z), torch.from_numpy(y), mask=mask)) == pytest.approx(per[[0, 1, 3]].mean(), abs=1e-12)


def test_unify_is_per_anchor_and():
    lab = torch.tensor([[[1, 1, 0], [1, 0, 0]]], dtype=torch.bool)
    assert unify_rule_labels(lab).tolist() == [[True, False, False]]
    with pytest.raises(ValueError, match="no rules"):
        unify_rule_labels(torch.zeros(2, 0, 3, dtype=torch.bool))


def test_independent_bernoulli_fits_two_positives_coupled_cannot():
    """The reference's q = sigmoid(log softmax) has q_k <= 1/2 and sum q < 1: with two compliant
    anchors it cannot reach q = 1 on both; independent sigmoids fit the labels."""
    y = torch.tensor([[1.0, 1.0, 0.0, 0.0]])

    def fit(loss_fn):
        z = torch.zeros(1, 4, requires_grad=True)
        opt = torch.optim.Adam([z], lr=0.1)
        for _ in range(300):
            opt.zero_grad()
            loss = loss_fn(z, y)
            loss.backward()
            opt.step()
        return z.detach(), float(loss.detach())

    z_ind, loss_ind = fit(rule_bce)
    z_cpl, loss_cpl = fit(coupled_rule_bce)
    q_ind = torch.sigmoid(z_ind)[0]
    q_cpl = torch.sigmoid(torch.log_softmax(z_cpl, -1))[0]
    assert q_ind[:2].min() > 0.95 and q_ind[2:].max() < 0.05 and loss_ind < 0.2
    assert q_cpl[:2].max() < 0.5 and q_cpl.sum() < 1.0  # structurally capped
    assert loss_cpl > 2 * np.log(2) - 1e-3  # >= 2 * BCE(1, 1/2) at best
