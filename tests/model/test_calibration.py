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


def test_one_temperature_per_group_recovers_opposite_errors():
    """Two groups erring in opposite directions (over-confident: labels drawn at T = 2;
    under-confident: at T = 0.5): one pooled T cannot fit both, one per group recovers each."""
    from model.calibration import apply_group_temperatures, fit_group_temperatures

    a, ya = _draw(8000, 6, 2.0, seed=3)
    b, yb = _draw(8000, 6, 0.5, seed=4)
    lp, y = torch.cat([a, b]), torch.cat([ya, yb])
    groups = ["standstill"] * len(a) + ["moving"] * len(b)
    t = fit_group_temperatures(lp, y, groups)
    assert abs(t["standstill"] - 2.0) / 2.0 < 0.08 and abs(t["moving"] - 0.5) / 0.5 < 0.08
    assert t["*"] == pytest.approx(fit_temperature(lp, y))
    p = apply_group_temperatures(lp, groups, t)
    pooled = apply_temperature(lp, t["*"])
    nll = lambda q: float(-torch.log(q.gather(1, y[:, None])).mean())  # noqa: E731
    assert nll(p) < nll(pooled) < nll(torch.softmax(lp, -1))
    torch.testing.assert_close(p[:3], apply_temperature(lp[:3], t["standstill"]))


def test_a_small_or_unseen_group_takes_the_pooled_temperature():
    from model.calibration import apply_group_temperatures, fit_group_temperatures

    lp, y = _draw(500, 4, 1.5, seed=5)
    groups = ["moving"] * 490 + ["unknown"] * 10  # 10 < MIN_GROUP_COUNT
    t = fit_group_temperatures(lp, y, groups)
    assert t["unknown"] == t["*"] and t["moving"] != t["*"]
    p = apply_group_temperatures(lp[:2], ["standstill", "moving"], t)  # standstill never seen
    torch.testing.assert_close(p[0], apply_temperature(lp[:1], t["*"])[0])
    with pytest.raises(ValueError, match="one group per sample"):
        fit_group_temperatures(lp, y, groups[:-1])
