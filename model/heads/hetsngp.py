"""Heteroscedastic SNGP head (Fortuin et al. 2021; Collier et al. 2021; paper Sec. III-B).

Shapes: B batch, m = ``in_dim``, K anchors, R = ``num_factors``, S Monte-Carlo samples.

Latent utilities (paper: ``u_i ~ N(g_i, Sigma(h))`` with a low-rank-plus-diagonal ``Sigma``):
    location   ``mu(h) = beta phi(h)``                  the SNGP logits (``gp.py``), [B, K]
    loadings   ``V(h) = reshape(A h + a, K x R)``       [B, K, R]  (R = model.num_factors, 15; never K)
    diagonal   ``d(h) = softplus(C h + c) + 1e-3``      [B, K]
    train:     ``u_s = mu + V eps_R,s + d * eps_K,s``, ``eps ~ N(0, I)`` drawn afresh from the
               global torch RNG at every training forward (the reference freezes them);
               ``p = (1/S) sum_s softmax(u_s / tau)``, ``logits = log p`` computed as
               ``logsumexp_s log_softmax - log S``, so ``cross_entropy(logits, y) = -log p_y``.
    eval:      edward2 HeteroscedasticSNGPLayer semantics (paper app. D: w_sngp = 0.1,
               w_het = 0.2): ``Cov[u] = V V^T + diag(w_het d^2 + w_sngp sigma^2_GP)``. Written
               as a GP draw plus heteroscedastic noise,
                   ``f = mu + sqrt(w_sngp) sigma_GP xi``            (epistemic: the GP posterior)
                   ``eps = V eps_R + sqrt(w_het) d * eps_K``         (aleatoric: label noise)
               so the predictive ``p_bar = E_{f,eps} softmax((f + eps) / tau)`` is unchanged.

Uncertainty decomposition at evaluation (:meth:`HetSNGPHead.predict`; Depeweg et al. 2018,
"Decomposition of uncertainty in Bayesian deep learning", with the heteroscedastic noise part of
the likelihood as in Collier et al. 2021 and edward2's HetSNGP): for GP draws ``f_i``,
``p_i = E_eps softmax((f_i + eps) / tau)`` (the noise-marginalised likelihood),
``total = H[p_bar]``, ``aleatoric = mean_i H[p_i]``, ``mutual_information = total - aleatoric``
(0 when sigma_GP = 0, rising with the GP variance); ``epistemic = sigma^2_GP(x)`` (the GP
variance, class-independent) as before. Estimator (``model/heads/predictive.py``, sizes and
measured accuracy there): S = 1000 joint samples for ``p_bar`` (the paper's plain estimator in
distribution) and a crossed grid of S_f = 64 antithetic GP draws x all S = 1000 het draws for the
decomposition, evaluated by two matrix products per sample (no S_f x S softmaxes); seeded common
random numbers, drawn once per seed and shared by the batch.
Multilabel (stage 1): the same decomposition per anchor with Bernoulli likelihoods
``q_k(f) = E_eps sigmoid((f_k + eps_k) / tau)``, averaged over anchors, by deterministic
quadrature on the 1-d marginals (``q_bar``: 1000 nodes; decomposition 32 x 64 nodes). Never
the reference's softmax-coupled ``sigmoid(log p)``; the training forward's multilabel output is
the MC-sigmoid ``q = (1/S) sum_s sigmoid(u_s / tau)``, ``logits = log q - log(1 - q)``.

The old eval output (aleatoric = expected entropy of the *joint* GP + noise samples) mixed the GP
draws into the aleatoric term: with zero GP variance and growing het noise it *fell* while the
mutual information grew. ``predict(..., estimator="plain")`` keeps the paper's plain joint
estimator for the probabilities (the decomposition then by the explicit nested grid).

The precision update uses the MAP probabilities ``softmax(mu)`` / ``sigmoid(mu)`` (eq. 1).
No prior is placed on the het parameters ``theta_u = (A, a, C, c)`` (paper Sec. III-C).
Parameter count at the paper preset (m = 4096, D = 1024, K = 415, R = 15): 27.64 M trainable
parameters in the head (27,637,232: ``A, a`` 25.50 M, ``C, c`` 1.70 M, GP layer 0.43 M), plus
6.29 M in buffers (RFF, precision); the reference's R = K has 705 M in ``A`` alone.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from model.api import ModelOutput
from model.config import ConfigKey
from model.heads.base import (
    GP_KEYS,
    GPHead,
    Task,
    binary_entropy,
    check_task,
    entropy,
    map_probs,
    register_head,
)
from model.heads.gp import RandomFeatureGP
from model.heads.predictive import (
    DEFAULT_GP_SAMPLES,
    ESTIMATORS,
    Estimator,
    Prediction,
    grid_size,
    het_sigmoid_fast,
    het_sigmoid_plain,
    het_softmax_fast,
    het_softmax_plain,
    mc_noise,
)

# multilabel quadrature of predict(estimator="fast"): GP nodes x het nodes of the decomposition
ML_GP_NODES, ML_HET_NODES = 32, 64


@register_head("hetsngp", models={"shift": {"uses_prior": True, "label": "SHIFT"},
                                  "shift-norules": {"uses_prior": False, "label": "SHIFT (without traffic rules)"}})
class HetSNGPHead(GPHead):
    """Args (constructor defaults): ``num_factors`` R (10), ``temperature`` tau (1.0; set per
    stage from ``stage*.temperature``, the paper uses 1.25 in stage 2), ``train_mc_samples`` (100),
    ``test_mc_samples`` (1000), ``sngp_var_weight`` (0.1), ``het_var_weight`` (0.2),
    ``min_scale`` (1e-3), ``eval_seed`` (0: the seed of the evaluation-mode forward),
    ``gp_samples`` (S_f = 64 GP draws of the decomposition); the rest go to
    :class:`RandomFeatureGP`. ``model.*`` keys: the GP layer's and those below, whose defaults
    (where a preset sets none) differ: ``num_factors`` 15, ``train_mc_samples`` 800,
    ``test_mc_samples`` 1000, ``w_sngp`` 0.1, ``w_het`` 0.2. A prior initialises the GP part
    (``prior_modules``), the noise layers only with ``include_het``."""

    config_keys = {
        **GP_KEYS,
        # rank R of the heteroscedastic factor covariance
        "num_factors": ConfigKey(15, check=lambda v: v >= 1, want=">= 1", binds_prior=True),
        "train_mc_samples": ConfigKey(800, check=lambda v: v >= 1, want=">= 1"),
        "test_mc_samples": ConfigKey(1000, check=lambda v: v >= 1, want=">= 1"),
        # test-time weight of the GP variance in the logit noise
        "w_sngp": ConfigKey(0.1, arg="sngp_var_weight", check=lambda v: v >= 0, want=">= 0"),
        # test-time weight of the heteroscedastic variance
        "w_het": ConfigKey(0.2, arg="het_var_weight", check=lambda v: v >= 0, want=">= 0"),
    }
    noise_modules = ("factor", "diag")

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
        eval_seed: int = 0,
        gp_samples: int = DEFAULT_GP_SAMPLES,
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
        self.eval_seed, self.gp_samples = eval_seed, gp_samples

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
        """``u [S, B, K]`` with fresh ``eps`` from the global torch RNG (the training forward)."""
        b, k = mu.shape
        u = mu + diag * torch.randn((num_samples, b, k), dtype=mu.dtype, device=mu.device)
        if v is not None:
            eps_r = torch.randn((num_samples, b, v.shape[-1]), dtype=mu.dtype, device=mu.device)
            u = u + torch.einsum("bkr,sbr->sbk", v, eps_r)
        return u

    # --- evaluation --------------------------------------------------------------------------
    def predict(self, h: torch.Tensor, *, task: Task = "multiclass", num_samples: int | None = None,
                seed: int | torch.Generator | None = None, estimator: Estimator = "fast",
                gp_samples: int | None = None) -> Prediction:
        """Evaluation-time prediction of features ``h [B, in_dim]`` (edward2 eval semantics
        whatever ``self.training`` is; never updates the precision).

        ``num_samples`` S (default ``test_mc_samples``), ``seed`` (int or ``torch.Generator``;
        default ``eval_seed``): the noise is drawn once per seed, shaped ``[S, ...]`` and shared by
        the batch (``predictive.mc_noise``), so a sample's result does not depend on the batch.
        ``estimator="fast"`` (default) or ``"plain"`` (the paper's plain joint MC estimator,
        explicit nested grid; slow), ``gp_samples`` S_f (default ``self.gp_samples``). Multilabel
        ``"fast"`` is deterministic quadrature (``seed`` unused; S nodes for ``q_bar``)."""
        check_task(task)
        if estimator not in ESTIMATORS:
            raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
        s = int(num_samples or self.test_mc_samples)
        sf = int(gp_samples or self.gp_samples)
        seed = self.eval_seed if seed is None else seed
        with torch.autocast(h.device.type, enabled=False):
            q = self.predictive_inputs(h)
            mu_t, gp_scale, v_t, diag_scale = q["mu"], q["gp_scale"], q["v"], q["diag_scale"]
            if task == "multiclass":
                noise = mc_noise(seed, s, self.num_classes, self.num_factors, mu_t.device, mu_t.dtype)
                fn = het_softmax_fast if estimator == "fast" else het_softmax_plain
                probs, logits, total, ale = fn(mu_t, gp_scale, v_t, diag_scale, noise, sf)
                sf = grid_size(s, sf)  # antithetic pairs
            elif estimator == "fast":
                het_sd = q["het_variance"].sqrt() / self.temperature
                sf = min(ML_GP_NODES, s)
                probs, logits, total, ale = het_sigmoid_fast(mu_t, gp_scale, het_sd, s, sf, min(ML_HET_NODES, s))
            else:
                noise = mc_noise(seed, s, self.num_classes, self.num_factors, mu_t.device, mu_t.dtype)
                probs, logits, total, ale = het_sigmoid_plain(mu_t, gp_scale, v_t, diag_scale, noise, sf)
                sf = grid_size(s, sf)  # antithetic pairs
        var = q["gp_variance"]
        return Prediction(
            probs=probs, logits=logits, mean_logits=mu_t, total=total, aleatoric=ale,
            mutual_information=(total - ale).clamp_min(0.0), epistemic=var, gp_variance=var,
            het_variance=q["het_variance"].mean(-1), task=task, estimator=estimator, num_samples=s, gp_samples=sf,
            seed=seed if isinstance(seed, int) else None)

    def predictive_inputs(self, h: torch.Tensor) -> dict[str, torch.Tensor]:
        """The evaluation noise model of ``h [B, m]`` (float32, or float64 for a float64 head),
        everything but the variances divided by tau: ``mu [B,K]``, ``gp_scale [B] =
        sqrt(w_sngp sigma^2) / tau`` (GP draw std), ``v [B,K,R]`` or None, ``diag_scale [B,K] =
        sqrt(w_het) d / tau``, ``gp_variance [B] = sigma^2``, ``het_variance [B,K] =
        (V V^T)_kk + w_het d_k^2`` (undivided)."""
        wdt = self.diag.weight.dtype
        dt = torch.float64 if wdt == torch.float64 else torch.float32
        with torch.autocast(h.device.type, enabled=False):  # AMP features: evaluated at the weights' precision
            hw = h.to(wdt)
            phi, mu = self.gp_layer(hw)
            var = self.gp_layer.variance(phi).to(dt)
            mu = mu.to(dt)
            v = None if self.factor is None else self.factor(hw).to(dt).view(h.shape[0], self.num_classes,
                                                                             self.num_factors)
            d = F.softplus(self.diag(hw).to(dt)) + self.min_scale
        t = self.temperature
        het_var = self.het_var_weight * d.square()
        if v is not None:
            het_var = het_var + v.square().sum(-1)
        return {"mu": mu / t, "gp_scale": torch.sqrt(self.sngp_var_weight * var) / t,
                "v": None if v is None else v / t, "diag_scale": math.sqrt(self.het_var_weight) * d / t,
                "gp_variance": var, "het_variance": het_var}

    def forward(self, h: torch.Tensor, task: Task = "multiclass", num_samples: int | None = None) -> ModelOutput:
        check_task(task)
        if not self.training:  # evaluation: seeded, batch-invariant predict (eval_seed)
            return self.predict(h, task=task, num_samples=num_samples).to_model_output()
        phi, mu, v, diag, _ = self.noise_parameters(h)
        if self.gp_layer.auto_update_precision:
            self.gp_layer.update_precision(phi.detach(), map_probs(mu.detach(), task), task)
        s = num_samples or self.train_mc_samples
        u = self.sample_utilities(mu, v, diag, s) / self.temperature
        epistemic = torch.zeros_like(mu[:, 0])
        het_var = diag.square().mean(-1) if v is None else (v.square().sum(-1) + diag.square()).mean(-1)
        log_s = math.log(s)
        # training mode has no GP draws (epistemic = 0), so the noise-marginal likelihood is
        # p_bar itself: aleatoric = total = H[p_bar], mutual information 0
        if task == "multiclass":
            log_p = torch.logsumexp(F.log_softmax(u, -1), 0) - log_s  # [B, K]
            pred_ent = entropy(log_p)
            details = {"predictive_entropy": pred_ent, "het_variance": het_var.detach()}
            return ModelOutput(log_p, log_p.exp(), epistemic, pred_ent, details)
        ls_pos, ls_neg = F.logsigmoid(u), F.logsigmoid(-u)
        log_q = torch.logsumexp(ls_pos, 0) - log_s
        log_1mq = torch.logsumexp(ls_neg, 0) - log_s
        ale = binary_entropy(log_q, log_1mq).mean(-1)
        return ModelOutput(log_q - log_1mq, log_q.exp(), epistemic, ale, {"het_variance": het_var.detach()})
