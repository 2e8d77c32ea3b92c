"""SNGP head (Liu et al. 2020; paper Sec. III-B): the random-feature GP layer with a Laplace
posterior as the output layer. Shapes: B batch, K anchors, S Monte-Carlo samples.

Training mode (``self.training``): logits are the MAP logits ``mu = beta phi(h)``; every
training forward adds its batch to the precision (``auto_update_precision``, edward2's
convention; the trainer calls :meth:`reset_precision` at the start of every epoch).
``epistemic`` is 0 while the precision is being accumulated.

Evaluation mode, with ``sigma^2(x) = phi^T Sigma phi`` the GP variance (see ``gp.py``):
    ``predictive="mean_field"`` (default): ``logits = mu / sqrt(1 + lambda sigma^2) / T``
        with ``lambda = mean_field_factor = pi/8`` (the probit approximation of
        ``E[softmax(f)]``, ``f ~ N(mu, sigma^2 I)``), ``T = temperature`` (test time only);
    ``predictive="mc"``: ``probs = (1/S) sum_s softmax(f_s / T)``, ``f_s ~ N(mu, sigma^2 I)``,
        ``logits = log probs``;
    ``predictive="map"``: ``logits = mu / T`` (ignores the covariance).
Outputs: ``epistemic = sigma^2(x)`` (GP variance); ``aleatoric`` = entropy of
``softmax(mu / T)`` for mean-field/MAP, the expected entropy ``(1/S) sum_s H[softmax(f_s/T)]``
for MC; ``details`` adds ``gp_variance``, ``predictive_entropy`` and (MC) ``mutual_information``
``= H[p] - E_s H[p_s]``.

Multilabel (stage 1): independent Bernoullis ``q_k = sigmoid(mu_k)`` in training and
``sigmoid(mu_k / sqrt(1 + lambda sigma^2) / T)`` (mean field; the classic probit approximation
of ``E[sigmoid(f_k)]``) at evaluation, also with ``predictive="mc"`` (a per-anchor marginal needs
no joint samples). The precision weights use ``q(1-q)``.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F

from model.api import ModelOutput
from model.heads.base import (
    GPHead,
    Task,
    binary_entropy,
    check_task,
    entropy,
    map_probs,
    register_head,
)
from model.heads.gp import RandomFeatureGP


@register_head("sngp")
class SNGPHead(GPHead):
    """Args: ``num_features`` D (1024), ``lengthscale``, ``normalize_input``, ``scale_features``,
    ``rff_init``, ``ridge``, ``precision_weight``, ``auto_update_precision`` (see ``gp.py``),
    ``mean_field_factor`` (pi/8), ``predictive`` ("mean_field" | "mc" | "map"), ``mc_samples``,
    ``temperature`` (test time)."""

    def __init__(
        self,
        in_dim: int,
        num_classes: int,
        *,
        mean_field_factor: float = math.pi / 8,
        predictive: Literal["mean_field", "mc", "map"] = "mean_field",
        mc_samples: int = 1000,
        temperature: float = 1.0,
        **gp_kwargs,
    ):
        super().__init__()
        if predictive not in ("mean_field", "mc", "map"):
            raise ValueError(f"predictive must be 'mean_field', 'mc' or 'map', got {predictive!r}")
        self.in_dim, self.num_classes = in_dim, num_classes
        self.gp_layer = RandomFeatureGP(in_dim, num_classes, **gp_kwargs)
        self.mean_field_factor, self.predictive = mean_field_factor, predictive
        self.mc_samples, self.temperature = mc_samples, temperature

    def forward(self, h: torch.Tensor, task: Task = "multiclass") -> ModelOutput:
        check_task(task)
        phi, mu = self.gp_layer(h)
        if self.training:
            if self.gp_layer.auto_update_precision:
                self.gp_layer.update_precision(phi.detach(), map_probs(mu.detach(), task), task)
            return self._output(mu, task, torch.zeros_like(mu[:, 0]))
        var = self.gp_layer.variance(phi)
        t = self.temperature
        if self.predictive == "mc" and task == "multiclass":
            f = mu + var.sqrt()[:, None] * torch.randn((self.mc_samples, *mu.shape), dtype=mu.dtype, device=mu.device)
            log_ps = F.log_softmax(f / t, -1)
            log_p = torch.logsumexp(log_ps, 0) - math.log(self.mc_samples)
            exp_ent = entropy(log_ps).mean(0)
            pred_ent = entropy(log_p)
            details = {"gp_variance": var, "predictive_entropy": pred_ent, "mutual_information": pred_ent - exp_ent}
            return ModelOutput(log_p, log_p.exp(), var, exp_ent, details)
        if self.predictive == "map":
            logits = mu / t
        else:
            # mean field (also used for multilabel with predictive="mc": the per-anchor
            # Bernoulli marginal needs no joint samples and the probit approximation is standard)
            logits = mu / torch.sqrt(1.0 + self.mean_field_factor * var)[:, None] / t
        return self._output(logits, task, var, mu / t)

    @staticmethod
    def _output(logits: torch.Tensor, task: str, var: torch.Tensor, map_logits: torch.Tensor | None = None) -> ModelOutput:
        map_logits = logits if map_logits is None else map_logits
        if task == "multiclass":
            log_p = F.log_softmax(logits, -1)
            ale = entropy(F.log_softmax(map_logits, -1))
            return ModelOutput(logits, log_p.exp(), var, ale, {"gp_variance": var, "predictive_entropy": entropy(log_p)})
        ale = binary_entropy(F.logsigmoid(map_logits), F.logsigmoid(-map_logits)).mean(-1)
        return ModelOutput(logits, torch.sigmoid(logits), var, ale, {"gp_variance": var})
