"""Heteroscedastic SNGP head (Fortuin et al. 2021; Collier et al. 2021; paper Sec. III-B).

Shapes: B batch, m = ``in_dim``, K anchors, R = ``num_factors``, S Monte-Carlo samples.

Latent utilities (paper: ``u_i ~ N(g_i, Sigma(h))`` with a low-rank-plus-diagonal ``Sigma``):
    location   ``mu(h) = beta phi(h)``                  the SNGP logits (``gp.py``), [B, K]
    loadings   ``V(h) = reshape(A h + a, K x R)``       [B, K, R]  (R default 10, never K)
    diagonal   ``d(h) = softplus(C h + c) + 1e-3``      [B, K]
    sample     ``u_s = mu + V eps_R,s + diag * eps_K,s``,  ``eps ~ N(0, I)`` drawn afresh at
               every forward pass (the reference freezes them at graph construction)
    train:     ``diag = d``
    eval:      ``diag = sqrt(w_het d^2 + w_sngp sigma^2_GP)`` (edward2 HeteroscedasticSNGPLayer
               semantics; paper app. D: w_sngp = 0.1, w_het = 0.2), ``V`` unchanged, so
               ``Cov[u] = V V^T + diag(w_het d^2 + w_sngp sigma^2_GP)``
    predictive ``p = (1/S) sum_s softmax(u_s / tau)``, ``tau`` = ``temperature`` (train and test,
               as in edward2); ``logits = log p`` computed as ``logsumexp_s log_softmax - log S``,
               so the stage-2 loss ``cross_entropy(logits, y) = -log p_y`` exactly.
Uncertainties (evaluation mode):
    ``epistemic = sigma^2_GP(x) = phi^T Sigma phi`` (GP variance, class-independent);
    ``aleatoric = (1/S) sum_s H[softmax(u_s / tau)]`` (expected entropy);
    ``details``: ``gp_variance``, ``predictive_entropy = H[p]``, ``mutual_information =
    H[p] - E_s H[p_s]`` (the spread of the joint GP + het samples), ``het_variance =
    mean_k (V V^T)_kk + d_k^2`` (input-dependent noise in logit space).
    In training mode ``epistemic = 0`` (the precision is being accumulated).

Multilabel (stage 1): the same utilities, independent per-anchor MC-sigmoid
``q_k = (1/S) sum_s sigmoid(u_s,k / tau)``, ``logits = log q - log(1 - q)`` (both terms by
logsumexp of log-sigmoids, so ``rule_bce`` is the exact MC Bernoulli likelihood). Never the
reference's softmax-coupled ``sigmoid(log p)``. ``aleatoric`` = mean_k E_s Bernoulli entropy.

The precision update uses the MAP probabilities ``softmax(mu)`` / ``sigmoid(mu)`` (eq. 1).
No prior is placed on the het parameters ``theta_u = (A, a, C, c)`` (paper Sec. III-C).
Parameter count at the paper preset (m = 4096, K = 415, R = 10): 19.14 M in total for the
head (the reference's R = K has 705 M in ``A`` alone).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from model.api import ModelOutput
from model.heads.base import GPHead, Task, check_task, entropy, map_probs, register_head
from model.heads.gp import RandomFeatureGP


@register_head("hetsngp")
class HetSNGPHead(GPHead):
    """Args: ``num_factors`` R (10), ``temperature`` tau (1.0; the paper uses 1.25 in stage 2),
    ``train_mc_samples`` (100), ``test_mc_samples`` (1000), ``sngp_var_weight`` (0.1),
    ``het_var_weight`` (0.2), ``min_scale`` (1e-3); the rest go to :class:`RandomFeatureGP`."""

    def __init__(
        self,
        in_dim: int,
        num_classes: int,
        *,
        num_factors: int = 10,
        temperature: float = 1.0,
        train_mc_samples: int = 100,
        test_mc_samples: int = 1000,
        sngp_var_weight: float = 0.1,
        het_var_weight: float = 0.2,
        min_scale: float = 1e-3,
        **gp_kwargs,
    ):
        super().__init__()
        if num_factors < 0:
            raise ValueError(f"num_factors must be >= 0, got {num_factors}")
        self.in_dim, self.num_classes, self.num_factors = in_dim, num_classes, num_factors
        self.gp_layer = RandomFeatureGP(in_dim, num_classes, **gp_kwargs)
        self.factor = nn.Linear(in_dim, num_classes * num_factors) if num_factors > 0 else None
        self.diag = nn.Linear(in_dim, num_classes)
        self.temperature, self.min_scale = temperature, min_scale
        self.train_mc_samples, self.test_mc_samples = train_mc_samples, test_mc_samples
        self.sngp_var_weight, self.het_var_weight = sngp_var_weight, het_var_weight

    def noise_parameters(self, h: torch.Tensor):
        """``(phi [B,D], mu [B,K], V [B,K,R] or None, diag [B,K], gp_var [B] or None)`` for the
        current mode (train: ``diag = d``; eval: the edward2 mixture)."""
        phi, mu = self.gp_layer(h)
        v = None if self.factor is None else self.factor(h).view(h.shape[0], self.num_classes, self.num_factors)
        d = F.softplus(self.diag(h)) + self.min_scale
        if self.training:
            return phi, mu, v, d, None
        var = self.gp_layer.variance(phi)
        diag = torch.sqrt(self.het_var_weight * d.square() + self.sngp_var_weight * var[:, None])
        return phi, mu, v, diag, var

    @staticmethod
    def sample_utilities(mu: torch.Tensor, v: torch.Tensor | None, diag: torch.Tensor, num_samples: int) -> torch.Tensor:
        """``u [S, B, K]`` with fresh ``eps`` from the global torch RNG."""
        b, k = mu.shape
        u = mu + diag * torch.randn((num_samples, b, k), dtype=mu.dtype, device=mu.device)
        if v is not None:
            eps_r = torch.randn((num_samples, b, v.shape[-1]), dtype=mu.dtype, device=mu.device)
            u = u + torch.einsum("bkr,sbr->sbk", v, eps_r)
        return u

    def forward(self, h: torch.Tensor, task: Task = "multiclass", num_samples: int | None = None) -> ModelOutput:
        check_task(task)
        phi, mu, v, diag, var = self.noise_parameters(h)
        if self.training and self.gp_layer.auto_update_precision:
            self.gp_layer.update_precision(phi.detach(), map_probs(mu.detach(), task), task)
        s = num_samples or (self.train_mc_samples if self.training else self.test_mc_samples)
        u = self.sample_utilities(mu, v, diag, s) / self.temperature
        epistemic = torch.zeros_like(mu[:, 0]) if var is None else var
        het_var = diag.square().mean(-1) if v is None else (v.square().sum(-1) + diag.square()).mean(-1)
        log_s = math.log(s)
        if task == "multiclass":
            log_ps = F.log_softmax(u, -1)  # [S, B, K]
            log_p = torch.logsumexp(log_ps, 0) - log_s
            exp_ent = entropy(log_ps).mean(0)
            pred_ent = entropy(log_p)
            details = {"predictive_entropy": pred_ent, "mutual_information": pred_ent - exp_ent, "het_variance": het_var.detach()}
            if var is not None:
                details["gp_variance"] = var
            return ModelOutput(log_p, log_p.exp(), epistemic, exp_ent, details)
        ls_pos, ls_neg = F.logsigmoid(u), F.logsigmoid(-u)
        log_q = torch.logsumexp(ls_pos, 0) - log_s
        log_1mq = torch.logsumexp(ls_neg, 0) - log_s
        exp_ent = -(ls_pos.exp() * ls_pos + ls_neg.exp() * ls_neg).mean(0).mean(-1)
        details = {"het_variance": het_var.detach()}
        if var is not None:
            details["gp_variance"] = var
        return ModelOutput(log_q - log_1mq, log_q.exp(), epistemic, exp_ent, details)
