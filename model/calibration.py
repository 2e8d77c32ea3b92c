"""Post-hoc temperature scaling of a trained model's predictive distribution (Guo et al. 2017).

Shapes: N samples, K anchors.

``p_T = softmax(log p / T)`` with one scalar ``T > 0`` chosen to minimise the mean NLL of the
ground-truth anchor on the *validation* role, then applied unchanged to the test role
(torch-uncertainty's ``TemperatureScaler``; the SNGP literature tunes its mean-field factor /
temperature the same way). ``log p`` is the model's final predictive log-probability (SNGP:
mean-field logits; HetSNGP: ``log p_bar`` of the MC mixture with the test-time variance mixing;
softmax: the logits), so every model is calibrated by the same rule and the comparison stays
fair. Dividing ``log p`` by ``T`` keeps the order of the anchors, so minADE/minFDE/RNK/miss rate
and the rule-violation rates do not change; only NLL, ECE and entropies do.

The mean NLL ``L(b) = mean_i [logsumexp_k(b l_ik) - b l_iy]`` is convex in ``b = 1/T`` (a
log-sum-exp of linear functions of b), hence unimodal in ``log T``: a golden-section search over
``log T`` in ``[log t_min, log t_max]`` finds the global minimum on that interval.

One temperature per group (:func:`fit_group_temperatures`): multi-domain temperature scaling
(Yu, Bates, Ma & Jordan 2022, "Robust calibration with multi-domain temperature scaling"; per
class: Frenkel & Goldberger 2021), here with the motion states of model.calibration_breakdown
(standstill / moving / unknown speed) as the domains: the breakdown shows them erring in
opposite directions, which one scalar cannot correct. Each group's T is fitted on the validation
samples of that group alone (the same golden-section search); a group with fewer than
``min_count`` validation samples takes the pooled T. The state is a model input, so the group of
a test sample is known at prediction time.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

__all__ = ["apply_group_temperatures", "apply_temperature", "fit_group_temperatures", "fit_temperature",
           "temperature_nll"]

#: Fewest validation samples a group needs for its own temperature (else the pooled one).
MIN_GROUP_COUNT = 30


def temperature_nll(log_probs: torch.Tensor, gt_class: torch.Tensor, temperature: float) -> float:
    """Mean ``-log softmax(log_probs / T)[y]`` in float64; ``log_probs [N, K]``, ``gt_class [N]``."""
    lp = F.log_softmax(log_probs.double() / temperature, -1)
    return float(-lp.gather(1, gt_class.long().view(-1, 1)).mean())


def fit_temperature(log_probs: torch.Tensor, gt_class: torch.Tensor, *, t_min: float = 0.05,
                    t_max: float = 20.0, tol: float = 1e-4) -> float:
    """The ``T`` in ``[t_min, t_max]`` minimising :func:`temperature_nll` (golden section on log T)."""
    if log_probs.dim() != 2 or gt_class.shape != log_probs.shape[:1]:
        raise ValueError(f"need log_probs [N, K] and gt_class [N], got {tuple(log_probs.shape)} "
                         f"and {tuple(gt_class.shape)}")
    if log_probs.shape[0] == 0:
        raise ValueError("cannot fit a temperature on zero samples")
    # -inf log-probs (a probability underflowed) would make the loss NaN at any T; clamp them
    lp = log_probs.double().clamp_min(math.log(torch.finfo(torch.float64).tiny))
    y = gt_class.long()

    def loss(log_t: float) -> float:
        return temperature_nll(lp, y, math.exp(log_t))

    invphi = (math.sqrt(5) - 1) / 2
    a, b = math.log(t_min), math.log(t_max)
    c, d = b - invphi * (b - a), a + invphi * (b - a)
    fc, fd = loss(c), loss(d)
    while b - a > tol:
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - invphi * (b - a)
            fc = loss(c)
        else:
            a, c, fc = c, d, fd
            d = a + invphi * (b - a)
            fd = loss(d)
    return math.exp((a + b) / 2)


def apply_temperature(log_probs: torch.Tensor, temperature: float) -> torch.Tensor:
    """``softmax(log_probs / T)`` as probabilities ``[N, K]``."""
    return torch.softmax(log_probs / temperature, -1)


def fit_group_temperatures(log_probs: torch.Tensor, gt_class: torch.Tensor, groups, *,
                           min_count: int = MIN_GROUP_COUNT) -> dict[str, float]:
    """``{group: T}`` for every group name in ``groups`` ([N] str, one per sample), each fitted on
    its own samples, plus ``"*"``: the pooled T (used for groups with < ``min_count`` samples and
    for groups unseen in validation)."""
    import numpy as np

    g = np.asarray(groups).astype(str)
    if g.shape != (log_probs.shape[0],):
        raise ValueError(f"need one group per sample: {g.shape} vs {tuple(log_probs.shape[:1])}")
    temps = {"*": fit_temperature(log_probs, gt_class)}
    for name in sorted(set(g.tolist())):
        rows = torch.from_numpy(np.flatnonzero(g == name))
        temps[name] = (fit_temperature(log_probs[rows], gt_class[rows]) if len(rows) >= min_count
                       else temps["*"])
    return temps


def apply_group_temperatures(log_probs: torch.Tensor, groups, temps: dict[str, float]) -> torch.Tensor:
    """``softmax(log_probs[i] / T[group_i])`` ``[N, K]``; a group without its own T takes ``temps["*"]``."""
    import numpy as np

    t = torch.tensor([temps.get(str(name), temps["*"]) for name in np.asarray(groups).astype(str)],
                     dtype=log_probs.dtype, device=log_probs.device)
    return torch.softmax(log_probs / t[:, None], -1)
