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
Outputs: ``epistemic = sigma^2(x)`` (GP variance); the entropy decomposition (Depeweg et al.
2018, "Decomposition of uncertainty in Bayesian deep learning"; the SNGP likelihood is
``softmax(f / T)`` itself, no label noise) by seeded common-random-number MC over the GP draws
``f_s ~ N(mu, sigma^2 I)``, ``s < S = mc_samples`` (``predictive.gp_softmax_mc``):
``aleatoric = (1/S) sum_s H[softmax(f_s / T)]`` (expected entropy), ``details``:
``predictive_entropy = total = H[(1/S) sum_s softmax(f_s / T)]``, ``mutual_information =
total - aleatoric``, ``gp_variance``. The probabilities follow ``predictive`` (for ``"mc"`` the
same draws). Earlier versions reported the MAP entropy ``H[softmax(mu / T)]`` as aleatoric for
mean-field/MAP, which ignores the GP draws.

Multilabel (stage 1): independent Bernoullis ``q_k = sigmoid(mu_k)`` in training and
``sigmoid(mu_k / sqrt(1 + lambda sigma^2) / T)`` (mean field; the classic probit approximation
of ``E[sigmoid(f_k)]``) at evaluation, also with ``predictive="mc"`` (a per-anchor marginal needs
no joint samples). The precision weights use ``q(1-q)``. Its decomposition is per anchor,
``E_f H_b[sigmoid(f_k / T)]`` and ``H_b[E_f sigmoid(f_k / T)]`` averaged over anchors, by
deterministic quantile quadrature (``mc_samples`` nodes).

:meth:`SNGPHead.predict` (``num_samples``, ``seed``) returns the typed
:class:`~model.heads.predictive.Prediction`; the evaluation-mode forward is
``predict(h, seed=self.eval_seed).to_model_output()``.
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
from model.heads.predictive import Prediction, gp_sigmoid_quadrature, gp_softmax_mc, mc_noise


@register_head("sngp", models={"sngp": {"uses_prior": False, "label": "SNGP_U (without rules)"},
                               "sngp-rules": {"uses_prior": True, "label": "SNGP (with rules)"}})
class SNGPHead(GPHead):
    """Args: ``num_features`` D (1024), ``lengthscale``, ``normalize_input``, ``scale_features``,
    ``rff_init``, ``ridge``, ``precision_weight``, ``auto_update_precision`` (see ``gp.py``),
    ``mean_field_factor`` (pi/8), ``predictive`` ("mean_field" | "mc" | "map"), ``mc_samples``,
    ``temperature`` (test time), ``eval_seed`` (0, the MC seed of the evaluation forward).
    ``model.*`` keys: those of the GP layer (:data:`~model.heads.base.GP_KEYS`)."""

    def __init__(
        self,
        in_dim: int,
        num_classes: int,
        *,
        mean_field_factor: float = math.pi / 8,
        predictive: Literal["mean_field", "mc", "map"] = "mean_field",
        mc_samples: int = 1000,
        temperature: float = 1.0,
        eval_seed: int = 0,
        **gp_kwargs,
    ):
        super().__init__()
        if predictive not in ("mean_field", "mc", "map"):
            raise ValueError(f"predictive must be 'mean_field', 'mc' or 'map', got {predictive!r}")
        self.in_dim, self.num_classes = in_dim, num_classes
        self.gp_layer = RandomFeatureGP(in_dim, num_classes, **gp_kwargs)
        self.mean_field_factor, self.predictive = mean_field_factor, predictive
        self.mc_samples, self.temperature = mc_samples, temperature
        self.eval_seed = eval_seed

    def predict(self, h: torch.Tensor, *, task: Task = "multiclass", num_samples: int | None = None,
                seed: int | torch.Generator | None = None, **_) -> Prediction:
        """Evaluation-time prediction (never updates the precision): probabilities per
        ``predictive``; the decomposition from S = ``num_samples`` (default ``mc_samples``) GP
        draws drawn from ``seed`` (default ``eval_seed``), shared by the batch."""
        check_task(task)
        s = int(num_samples or self.mc_samples)
        seed = self.eval_seed if seed is None else seed
        with torch.autocast(h.device.type, enabled=False):
            w = self.gp_layer.beta.weight
            dt = torch.float64 if w.dtype == torch.float64 else torch.float32
            phi, mu = self.gp_layer(h.to(w.dtype))  # AMP features are evaluated at full precision
            var = self.gp_layer.variance(phi)
            mu, var = mu.to(dt), var.to(dt)
            t = self.temperature
            mu_t, g = mu / t, var.sqrt() / t
            mf = mu / torch.sqrt(1.0 + self.mean_field_factor * var)[:, None] / t
            if task == "multiclass":
                noise = mc_noise(seed, s, self.num_classes, 0, mu.device, dt)
                p_mc, total, ale = gp_softmax_mc(mu_t, g, noise)
                if self.predictive == "mc":
                    probs = p_mc
                    logits = torch.log(p_mc.clamp_min(torch.finfo(dt).tiny))
                else:
                    logits = mu_t if self.predictive == "map" else mf
                    probs = torch.softmax(logits, -1)
            else:
                _, total, ale = gp_sigmoid_quadrature(mu_t, g, s)
                logits = mu_t if self.predictive == "map" else mf
                probs = torch.sigmoid(logits)
        return Prediction(probs=probs, logits=logits, mean_logits=mu_t, total=total, aleatoric=ale,
                          mutual_information=(total - ale).clamp_min(0.0), epistemic=var, gp_variance=var,
                          task=task, estimator=self.predictive, num_samples=s, gp_samples=s,
                          seed=seed if isinstance(seed, int) else None)

    def forward(self, h: torch.Tensor, task: Task = "multiclass") -> ModelOutput:
        check_task(task)
        if not self.training:
            return self.predict(h, task=task).to_model_output()
        phi, mu = self.gp_layer(h)
        if self.gp_layer.auto_update_precision:
            self.gp_layer.update_precision(phi.detach(), map_probs(mu.detach(), task), task)
        zeros = torch.zeros_like(mu[:, 0])
        if task == "multiclass":
            log_p = F.log_softmax(mu, -1)
            ent = entropy(log_p)
            return ModelOutput(mu, log_p.exp(), zeros, ent, {"gp_variance": zeros, "predictive_entropy": ent})
        ale = binary_entropy(F.logsigmoid(mu), F.logsigmoid(-mu)).mean(-1)
        return ModelOutput(mu, torch.sigmoid(mu), zeros, ale, {"gp_variance": zeros})
