"""Post-hoc temperature scaling (model.calibration): the fitted T minimises the validation NLL."""

import math

import pytest
import torch

from model.calibration import apply_temperature, fit_temperature, temperature_nll


def _draw(n: int, k: int, true_t: float, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    logits = 3.0 * torch.randn(n, k, generator=g, dtype=torch.float64)
    y = torch.multinomial(torch.softmax(logits / true_t, -1), 1, generator=g).squeeze(1)
    return torch.log_softmax(logits, -1), y


@pytest.mark.parametrize("true_t", [0.5, 2.0])
def test_fitted_temperature_minimises_nll_and_recovers_the_generating_one(true_t):
    lp, y = _draw(20000, 6, true_t)
    t = fit_temperature(lp, y)
    best = temperature_nll(lp, y, t)
    grid = torch.logspace(math.log10(0.06), math.log10(19.0), 200).tolist()
    assert all(best <= temperature_nll(lp, y, g) + 1e-9 for g in grid)
    assert abs(t - true_t) / true_t < 0.08  # the labels were drawn at true_t
    assert best < temperature_nll(lp, y, 1.0)


def test_hand_computed_two_class_case():
    # every sample: log p = (log 0.75, log 0.25); labels: class 0 in 9 of 10 samples, so the NLL
    # is minimised where softmax(log p / T)[0] = 0.9: 3^(1/T) = 9 -> T = 1/2
    lp = torch.log(torch.tensor([[0.75, 0.25]] * 10))
    y = torch.tensor([0] * 9 + [1])
    assert fit_temperature(lp, y) == pytest.approx(0.5, rel=1e-3)


def test_temperature_keeps_the_anchor_order_and_normalises():
    lp, _ = _draw(50, 9, 1.0, seed=1)
    p = apply_temperature(lp, 0.3)
    assert torch.allclose(p.sum(-1), torch.ones(50, dtype=p.dtype))
    assert torch.equal(p.argsort(-1), lp.argsort(-1))


def test_rejects_bad_shapes():
    with pytest.raises(ValueError, match="zero samples"):
        fit_temperature(torch.zeros(0, 3), torch.zeros(0, dtype=torch.long))
    with pytest.raises(ValueError, match="N, K"):
        fit_temperature(torch.zeros(4, 3), torch.zeros(5, dtype=torch.long))
