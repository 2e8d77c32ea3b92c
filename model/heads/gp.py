"""Random-feature GP output layer with a Laplace posterior (paper Sec. III-B, eq. 1 and 3; app. A).

Shapes: B batch, m input features (``in_dim``), D random features, K classes.

Feature map (paper app. A, Rahimi & Recht):
    ``h~ = LayerNorm(h)`` (optional, ``normalize_input``), ``z = h~ / lengthscale``,
    ``phi(h) = s * cos(z W^T + b)`` with ``W [D, m]`` entries N(0, 1) (or orthogonal random
    features, ``rff_init="orf"``), ``b ~ U[0, 2 pi)``, both fixed (buffers), and
    ``s = sqrt(2/D)`` (``scale_features=True``, the paper's scaling) so that
    ``phi(x)^T phi(x') -> exp(-||z - z'||^2 / 2)``, the RBF kernel with this lengthscale.
    ``amplitude`` a (default 1) multiplies ``s``: the kernel becomes ``a^2 exp(-||z - z'||^2/2)``,
    the GP's output scale (prior logit std a under ``beta ~ N(0, I)``, ridge 1). It matters for
    training speed as much as for the prior: with ``||phi|| = a`` one SGD step on ``beta`` moves
    a logit by ``lr * a^2 * (p - y)``, so at a = 1 (``||phi|| = 1``) the logits of 415 classes
    grow far more slowly than a softmax head's and the het noise of HetSNGP, not its mean, ends
    up carrying the prediction. The reference's unscaled features amount to ``a^2 = D/2``.

    Deviations from the reference, on purpose: the reference uses no ``sqrt(2/D)`` (its Gram
    matrix is ``(D/2) k``, which makes the ridge prior 2/D times weaker than the paper's
    ``theta ~ N(0, I)``), and its ``gp_kernel_scale`` is inert because edward2 applies it only
    without LayerNorm. Here the lengthscale is applied after the LayerNorm, always. Default
    ``lengthscale = 0.3125 * sqrt(m)``: 20 at m = 4096, the reference's effective lengthscale
    (ORF stddev 0.05), and scale-consistent for the small test presets.
    LayerNorm (the reference's and edward2's default, kept as the default here) makes the map
    invariant to the scale and offset of h, so distance awareness holds for directions in h
    space but not along rays; ``normalize_input=False`` (UB's ImageNet HetSNGP) keeps full
    distance awareness but needs a lengthscale matched to ||h|| (tested both ways).

Logits: ``mu = phi beta^T`` with ``beta [K, D]`` (``self.beta.weight``), no bias, N(0, 0.01^2) init.

Laplace precision (eq. 1; eq. 3 with an informative prior):
    ``P = gamma * P~ + sum_i w_i phi_i phi_i^T``, one [D, D] matrix shared by all classes.
    ``P~`` is ``ridge * I`` without a prior, the prior's ``Sigma~^{-1}`` with one
    (:meth:`set_prior_precision`). The paper's per-class weight ``p_ic (1 - p_ic)`` would need K
    matrices of D x D (415 x 1024^2 floats); like every SNGP implementation we share one matrix
    and pick the per-sample weight ``w_i`` by ``precision_weight``:
        ``"max"`` (default, multiclass): ``p_max (1 - p_max)`` of the top class, i.e. the
        curvature of the class the prediction is about (as in SNGP's multiclass code);
        ``"mean"``: ``mean_c p_ic (1 - p_ic)`` (the average of the K per-class precisions);
        ``"gaussian"``: ``w_i = 1``, a Gaussian likelihood, what the reference accumulates.
    For multilabel probabilities (independent Bernoullis) ``"max"`` is replaced by ``"mean"``:
    there is no "top" class, and the K Bernoulli curvatures ``q_c (1 - q_c)`` are averaged.
    ``p`` is the MAP prediction ``softmax(mu)`` (``sigmoid(mu)`` for multilabel), as in eq. 1.
    The sum runs over one epoch: :meth:`reset_precision` at the start of every epoch (the
    reference never resets), so each epoch gives a one-pass posterior precision; training keeps
    the selected (best) epoch's (``best.pt`` holds it as a buffer, and ``fit`` reloads it).

Covariance: ``Sigma = P^{-1}`` by Cholesky, computed once and cached until the next update or
reset; the epistemic variance of a test input is ``sigma^2(x) = phi(x)^T Sigma phi(x)`` (the
same for all classes: the GP prior is shared).
"""

from __future__ import annotations

import math
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

PrecisionWeight = Literal["max", "mean", "gaussian"]

__all__ = ["RandomFeatureGP", "orthogonal_random_features", "precision_weights"]


def orthogonal_random_features(num_features: int, in_dim: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """ORF (Yu et al. 2016): stacked random orthogonal blocks with chi(in_dim) row norms, [D, m]."""
    n_blocks = math.ceil(num_features / in_dim)
    q, _ = torch.linalg.qr(torch.randn(n_blocks, in_dim, in_dim, generator=generator))  # batched
    w = q.transpose(1, 2).reshape(n_blocks * in_dim, in_dim)[:num_features]  # rows orthonormal per block
    norms = torch.randn(num_features, in_dim, generator=generator).norm(dim=1, keepdim=True)
    return w * norms


def precision_weights(probs: torch.Tensor, rule: str, task: str = "multiclass") -> torch.Tensor:
    """Per-sample Laplace weights ``w [B]`` from probabilities ``probs [B, K]`` (see module doc)."""
    if rule == "gaussian":
        return probs.new_ones(probs.shape[0])
    if rule == "max" and task == "multiclass":
        p = probs.max(-1).values
        return p * (1 - p)
    if rule in ("mean", "max"):
        return (probs * (1 - probs)).mean(-1)
    raise ValueError(f"precision_weight must be 'max', 'mean' or 'gaussian', got {rule!r}")


class RandomFeatureGP(nn.Module):
    """RFF GP layer: ``forward(h [B, m]) -> (phi [B, D], mu [B, K])``; Laplace precision buffers."""

    def __init__(
        self,
        in_dim: int,
        num_classes: int,
        num_features: int = 1024,
        lengthscale: float | None = None,
        normalize_input: bool = True,
        scale_features: bool = True,
        rff_init: Literal["gaussian", "orf"] = "gaussian",
        ridge: float = 1.0,
        amplitude: float = 1.0,
        precision_weight: PrecisionWeight = "max",
        beta_init_std: float = 0.01,
        auto_update_precision: bool = True,
    ):
        super().__init__()
        if precision_weight not in ("max", "mean", "gaussian"):
            raise ValueError(f"precision_weight must be 'max', 'mean' or 'gaussian', got {precision_weight!r}")
        self.in_dim, self.num_classes, self.num_features = in_dim, num_classes, num_features
        self.lengthscale = float(lengthscale) if lengthscale is not None else 0.3125 * math.sqrt(in_dim)
        if amplitude <= 0:
            raise ValueError(f"amplitude must be > 0, got {amplitude}")
        self.amplitude = float(amplitude)
        self.feature_scale = amplitude * (math.sqrt(2.0 / num_features) if scale_features else 1.0)
        self.precision_weight = precision_weight
        self.auto_update_precision = auto_update_precision
        self.norm: nn.Module = nn.LayerNorm(in_dim) if normalize_input else nn.Identity()
        if rff_init == "gaussian":
            w = torch.randn(num_features, in_dim)
        elif rff_init == "orf":
            w = orthogonal_random_features(num_features, in_dim)
        else:
            raise ValueError(f"rff_init must be 'gaussian' or 'orf', got {rff_init!r}")
        self.register_buffer("rff_weight", w)
        self.register_buffer("rff_bias", torch.rand(num_features) * (2 * math.pi))
        self.beta = nn.Linear(num_features, num_classes, bias=False)
        nn.init.normal_(self.beta.weight, std=beta_init_std)
        eye = torch.eye(num_features)
        self.register_buffer("prior_precision", ridge * eye)  # gamma * P~ (or ridge * I)
        self.register_buffer("precision", ridge * eye.clone())
        self.register_buffer("n_accumulated", torch.zeros((), dtype=torch.long))
        self._cov: torch.Tensor | None = None
        self._cov_key: tuple | None = None

    # --- features and logits ---------------------------------------------------------------
    def features(self, h: torch.Tensor) -> torch.Tensor:
        """``phi(h) [B, D]`` (see module doc)."""
        z = self.norm(h) / self.lengthscale
        return self.feature_scale * torch.cos(F.linear(z, self.rff_weight, self.rff_bias))

    def forward(self, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        phi = self.features(h)
        return phi, self.beta(phi)

    # --- Laplace precision -----------------------------------------------------------------
    def _invalidate(self) -> None:
        self._cov = None

    @torch.no_grad()
    def reset_precision(self) -> None:
        """``P <- gamma P~`` (or ``ridge I``): call at the start of every epoch."""
        self.precision.copy_(self.prior_precision)
        self.n_accumulated.zero_()
        self._invalidate()

    @torch.no_grad()
    def set_prior_precision(self, prior_precision: torch.Tensor, gamma: float = 1.0) -> None:
        """Start the posterior precision at ``gamma * Sigma~^{-1}`` (paper eq. 3) and reset."""
        if prior_precision.shape != self.precision.shape:
            raise ValueError(f"prior precision has shape {tuple(prior_precision.shape)}, expected {tuple(self.precision.shape)}")
        self.prior_precision.copy_(gamma * prior_precision.to(self.precision))
        self.reset_precision()

    @torch.no_grad()
    def assign_precision(self, precision: torch.Tensor) -> None:
        """``P <- precision`` (in place, e.g. the sum of every DDP rank's increments of an epoch)."""
        self.precision.copy_(precision)
        self._invalidate()

    @torch.no_grad()
    def update_precision(self, phi: torch.Tensor, probs: torch.Tensor | None = None, task: str = "multiclass") -> None:
        """``P += sum_i w_i phi_i phi_i^T`` for a batch ``phi [B, D]``; ``probs [B, K]`` give the
        weights (not needed for ``precision_weight="gaussian"``)."""
        if probs is None:
            if self.precision_weight != "gaussian":
                raise ValueError("update_precision needs probs unless precision_weight='gaussian'")
            probs = phi.new_zeros(phi.shape[0], 1)
        phi = phi.to(self.precision.dtype)  # accumulate in the buffer's precision, not fp16
        w = precision_weights(probs.to(phi), self.precision_weight, task)
        with torch.autocast(phi.device.type, enabled=False):
            self.precision.add_((phi * w[:, None]).t() @ phi)
        self.n_accumulated.add_(phi.shape[0])
        self._invalidate()

    def covariance(self) -> torch.Tensor:
        """``Sigma = P^{-1} [D, D]`` via Cholesky, cached until the precision changes."""
        key = (self.precision._version, self.precision.data_ptr(), self.precision.dtype, self.precision.device)
        if self._cov is None or self._cov_key != key:  # any in-place change of P invalidates
            chol, info = torch.linalg.cholesky_ex(self.precision)
            if int(info) != 0:
                raise RuntimeError("GP precision matrix is not positive definite (ridge too small or corrupt prior)")
            self._cov = torch.cholesky_inverse(chol)
            self._cov_key = key
        return self._cov

    def variance(self, phi: torch.Tensor) -> torch.Tensor:
        """Epistemic variance ``sigma^2(x) = phi^T Sigma phi`` per sample, ``[B]``."""
        cov = self.covariance()
        with torch.autocast(phi.device.type, enabled=False):
            p = phi.to(cov.dtype)
            return ((p @ cov) * p).sum(-1).clamp_min(0.0)

    def _load_from_state_dict(self, *args, **kwargs):
        self._invalidate()
        super()._load_from_state_dict(*args, **kwargs)

    def _apply(self, fn, *args, **kwargs):  # .to()/.double() invalidate the cache too
        self._invalidate()
        return super()._apply(fn, *args, **kwargs)
