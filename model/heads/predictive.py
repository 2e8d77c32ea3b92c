"""Evaluation-time predictive distribution and its uncertainty decomposition, shared by the heads.

Shapes: B batch, K anchors, R factors, S Monte-Carlo samples (``num_samples``), S_f GP draws
(``gp_samples``), N quadrature nodes.

Decomposition (Depeweg et al. 2018, "Decomposition of uncertainty in Bayesian deep learning for
efficient and risk-sensitive learning", ICML, eq. 5-6; for heteroscedastic classifiers the noise
is part of the likelihood, Collier et al. 2021, "Correlated input-dependent label noise in
large-scale image classification", CVPR; the HetSNGP head of Fortuin et al. 2021, "Deep classifiers
with label noise modeling and distance awareness", edward2 ``HeteroscedasticSNGPLayer``):

    GP draw       f ~ N(mu, s_f^2 I)             (the epistemic part: the Laplace GP posterior)
    likelihood    p(y | f) = E_eps softmax((f + eps) / tau),  eps ~ N(0, Sigma_het)
                  (the heteroscedastic noise is marginalised *inside* the likelihood)
    predictive    p_bar = E_f p(y | f)
    total         H[p_bar]
    aleatoric     E_f H[p(y | f)]                 (expected entropy of the noise-marginal likelihood)
    mutual info   total - aleatoric = I(y; f)     (>= 0; 0 when the GP variance is 0)

Multilabel (stage 1): the same per anchor with Bernoulli likelihoods
``q_k(f) = E_eps sigmoid((f_k + eps_k) / tau)`` and binary entropies, averaged over the K anchors.

Common random numbers: the standard-normal noise is a function of ``(seed, S, K, R)`` only
(:func:`mc_noise`, drawn once on the CPU in float64 from ``torch.Generator().manual_seed(seed)``
and cached), shaped ``[S, ...]`` without a batch dimension and shared by every sample of a
batch. A sample's prediction therefore does not depend on the batch size, on its neighbours in
the batch, on the device's RNG or on how many torch threads run (beyond float rounding).

Noise layout, ``McNoise``: ``gp [S, K]`` (GP draws), ``diag [S, K]`` (diagonal het noise),
``factor [S, R]`` (low-rank het noise), independent N(0, 1).

Estimators (``head.predict(..., estimator=)``), sizes as used by ``HetSNGPHead``:

* ``"fast"`` (default), multiclass (:func:`het_softmax_fast`): ``p_bar`` from S = 1000 iid
  joint samples, the paper's plain estimator in distribution (so the same error;
  tests/model/test_mc_estimator.py); the decomposition on the crossed grid of S_f = 64
  antithetic GP draws x all S = 1000 het draws, by two matrix products per sample instead of
  S_f x S softmaxes. Measured against a 512 x 4000 grid at K = 415 (3 inputs x 6 seeds per
  regime: GP-dominated, het-dominated, mixed): aleatoric RMS error 0.04-0.08 nats (bias
  -0.02 to -0.03: the O(1/S) downward bias of a plug-in entropy, which the plain 1000-sample
  ``H[p_bar]`` has as well), mutual information RMS error 0.0003-0.06 nats (<= 6 % relative,
  bias -2 % where the GP dominates; S_f = 32 would be -6 %).
* ``"fast"``, multilabel (:func:`het_sigmoid_fast`): deterministic quadrature of the 1-d
  marginals, :func:`quantile_nodes`: S = 1000 nodes for ``q_bar``, 32 GP x 64 het nodes for the
  decomposition (vs 150-node Gauss-Hermite: <= 2e-4 in ``q_bar``, <= 2e-3 nats in the entropies).
* ``"plain"``: the paper's joint draws ``u_s = mu + V eps_R,s + sqrt(w_het d^2 + w_sngp
  sigma^2) eps_K,s`` for the probabilities and the explicit nested grid (S_f x S softmaxes or
  sigmoids; slow) for the decomposition: the reference the fast path is tested against.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Literal, get_args

import torch
import torch.nn.functional as F

from model.api import ModelOutput

__all__ = [
    "Prediction", "McNoise", "mc_noise", "Estimator", "ESTIMATORS", "quantile_nodes",
    "softmax_entropy", "bernoulli_entropy", "het_softmax_fast", "het_softmax_plain",
    "het_sigmoid_fast", "het_sigmoid_plain", "DEFAULT_GP_SAMPLES", "grid_gp_noise", "grid_size", "gp_softmax_mc",
    "gp_sigmoid_quadrature", "block_rows",
]

Estimator = Literal["fast", "plain"]
ESTIMATORS: tuple[str, ...] = get_args(Estimator)
DEFAULT_GP_SAMPLES = 64  # S_f: GP draws of the nested decomposition (x all S het draws)
BLOCK_ELEMENTS = 1 << 16  # fast paths: one [s_block, K] block of draws, 256 KiB in float32 (L2)
CHUNK_ELEMENTS = 1 << 21  # plain paths: elements of one [b, S, K] work tensor


@dataclass
class Prediction:
    """A head's evaluation-time prediction (``head.predict``).

    Attributes (B batch, K anchors):
        probs: [B, K] predictive probabilities: ``p_bar`` (multiclass, rows sum to 1) or the
            per-anchor Bernoulli ``q_bar_k`` (multilabel).
        logits: [B, K] ``log p_bar`` (multiclass; ``softmax(logits) == probs``) or
            ``logit(q_bar)`` (multilabel; ``sigmoid(logits) == probs``).
        mean_logits: [B, K] the location logits ``mu / tau`` (the GP MAP logits; the softmax
            head's logits).
        total: [B] total uncertainty ``H[p_bar]`` (nats; multilabel: mean over anchors of the
            Bernoulli entropy of ``q_bar_k``).
        aleatoric: [B] ``E_f H[p(y|f)]`` with the heteroscedastic noise marginalised inside the
            likelihood (module docstring).
        mutual_information: [B] ``total - aleatoric`` >= 0, the epistemic part of the entropy.
        epistemic: [B] the ``ModelOutput.epistemic`` convention: the GP variance ``sigma^2(x)``
            for GP heads, 0 for the softmax head.
        gp_variance: [B] ``sigma^2(x) = phi^T Sigma phi``, or None (softmax head).
        het_variance: [B] mean over anchors of the heteroscedastic logit variance
            ``(V V^T)_kk + w_het d_k^2`` at evaluation, or None.
        task, estimator, num_samples, gp_samples, seed: how it was computed.
    """

    probs: torch.Tensor
    logits: torch.Tensor
    mean_logits: torch.Tensor
    total: torch.Tensor
    aleatoric: torch.Tensor
    mutual_information: torch.Tensor
    epistemic: torch.Tensor
    gp_variance: torch.Tensor | None = None
    het_variance: torch.Tensor | None = None
    task: str = "multiclass"
    estimator: str = "fast"
    num_samples: int = 0
    gp_samples: int = 0
    seed: int | None = None

    def to_model_output(self) -> ModelOutput:
        """The :class:`ModelOutput` of this prediction (``epistemic`` = GP variance,
        ``aleatoric`` = expected entropy; ``details`` carry the rest)."""
        details = {"predictive_entropy": self.total, "total_uncertainty": self.total,
                   "mutual_information": self.mutual_information}
        if self.gp_variance is not None:
            details["gp_variance"] = self.gp_variance
        if self.het_variance is not None:
            details["het_variance"] = self.het_variance
        return ModelOutput(self.logits, self.probs, self.epistemic, self.aleatoric, details)


# ----------------------------------------------------------------------------- noise

@dataclass(frozen=True)
class McNoise:
    gp: torch.Tensor  # [S, K]
    diag: torch.Tensor  # [S, K]
    factor: torch.Tensor  # [S, R]

    def to(self, device, dtype) -> McNoise:
        return McNoise(self.gp.to(device, dtype), self.diag.to(device, dtype), self.factor.to(device, dtype))


_NOISE_CACHE: OrderedDict[tuple, McNoise] = OrderedDict()
_NOISE_CACHE_SIZE = 8


def mc_noise(seed: int | torch.Generator, num_samples: int, num_classes: int, num_factors: int,
             device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32) -> McNoise:
    """Standard-normal noise ``(gp [S,K], diag [S,K], factor [S,R])`` for ``seed``.

    An int seed draws, in this order, from ``torch.Generator("cpu").manual_seed(seed)`` in
    float64 and rounds to ``dtype``: the same numbers on every device and in every dtype
    (cached, LRU of 8). A ``torch.Generator`` is drawn from directly (consumed, not cached)."""
    if isinstance(seed, torch.Generator):
        return _draw(seed, num_samples, num_classes, num_factors).to(device, dtype)
    seed = int(seed)
    base_key = (seed, num_samples, num_classes, num_factors)
    key = (*base_key, str(torch.device(device)), dtype)
    hit = _NOISE_CACHE.get(key)
    if hit is not None:
        _NOISE_CACHE.move_to_end(key)
        return hit
    base = _NOISE_CACHE.get((*base_key, "cpu", torch.float64))
    if base is None:
        base = _draw(torch.Generator(device="cpu").manual_seed(seed), num_samples, num_classes, num_factors)
        _remember((*base_key, "cpu", torch.float64), base)
    out = base.to(device, dtype)
    _remember(key, out)
    return out


def _draw(gen: torch.Generator, num_samples: int, num_classes: int, num_factors: int) -> McNoise:
    """``gp``, ``diag``, ``factor`` in this order, float64, on the generator's device."""
    shapes = ((num_samples, num_classes), (num_samples, num_classes), (num_samples, num_factors))
    return McNoise(*(torch.randn(s, generator=gen, dtype=torch.float64, device=gen.device) for s in shapes))


def _remember(key: tuple, value: McNoise) -> None:
    _NOISE_CACHE[key] = value
    _NOISE_CACHE.move_to_end(key)
    while len(_NOISE_CACHE) > _NOISE_CACHE_SIZE:
        _NOISE_CACHE.popitem(last=False)


def grid_gp_noise(noise: McNoise, gp_samples: int) -> torch.Tensor:
    """The S_f standardised GP draws ``[S_f, K]`` of the decomposition grid: antithetic pairs
    ``(+xi_i, -xi_i)``, ``i < S_f / 2``, from the first rows of ``noise.gp`` (S_f is rounded up to
    an even number, at least 2 and at most 2 S, :func:`grid_size`: at most S rows are used). The
    pairs cancel the first-order term of the GP spread, so the grid's ``total``, ``aleatoric``
    and mutual information carry far less MC error (and the mutual information far less of its
    O(1/S_f) downward bias) than S_f independent draws."""
    xi = noise.gp[:grid_size(noise.gp.shape[0], gp_samples) // 2]
    return torch.cat([xi, -xi])


def grid_size(num_samples: int, gp_samples: int) -> int:
    """The number of GP draws :func:`grid_gp_noise` makes of ``gp_samples`` with S =
    ``num_samples`` rows of noise: ``gp_samples`` rounded up to even, at least 2, at most 2 S."""
    return 2 * max(1, min(num_samples, (gp_samples + 1) // 2))


def quantile_nodes(n: int, dtype: torch.dtype = torch.float64, device=None) -> torch.Tensor:
    """``n`` equal-weight nodes of N(0, 1): the conditional means ``z_i = E[z | z in cell_i]``
    of the n equal-probability cells ``(Phi^-1(i/n), Phi^-1((i+1)/n))``, i.e.
    ``z_i = n (phi(e_i) - phi(e_i+1))``. ``mean_i g(z_i)`` is exact for linear g, its error
    O(1/n^2) for smooth g and O(1/n) (at most one cell's weight) for a step: never worse than n
    MC samples' O(1/sqrt(n)), and deterministic."""
    i = torch.arange(n + 1, dtype=torch.float64)
    e = math.sqrt(2.0) * torch.erfinv(2 * i / n - 1)  # cell edges, -inf .. inf
    pdf = torch.exp(-0.5 * e.square()) / math.sqrt(2 * math.pi)  # 0 at +-inf
    z = n * (pdf[:-1] - pdf[1:])
    return z.to(device=device, dtype=dtype)


# ----------------------------------------------------------------------------- entropies

def softmax_entropy(p: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """``-sum p log p`` (nats) along ``dim``, 0 log 0 = 0."""
    return -torch.special.xlogy(p, p).sum(dim)


def bernoulli_entropy(q: torch.Tensor) -> torch.Tensor:
    """Elementwise Bernoulli entropy (nats) of probabilities ``q``."""
    r = 1 - q
    return -(torch.special.xlogy(q, q) + torch.special.xlogy(r, r))


def block_rows(s: int, k: int) -> int:
    """Het draws per block: a function of (S, K) only, so a sample's arithmetic does not
    depend on the batch."""
    return max(16, min(s, BLOCK_ELEMENTS // max(k, 1)))


def _batch_chunks(n: int, per_item: int, cap: int = 4):
    """Slices of at most ``cap`` samples (one block of ``per_item`` elements each): a few samples
    per block amortise the Python overhead; the per-sample arithmetic is the same for any cap."""
    b = max(1, min(cap, (4 * BLOCK_ELEMENTS) // max(per_item, 1)))
    for i in range(0, n, b):
        yield slice(i, min(n, i + b))


def _chunks(n: int, per_item: int):
    b = max(1, CHUNK_ELEMENTS // max(per_item, 1))
    for i in range(0, n, b):
        yield slice(i, min(n, i + b))


# ----------------------------------------------------------------------------- multiclass

def het_softmax_fast(mu: torch.Tensor, gp_scale: torch.Tensor, v: torch.Tensor | None, diag_scale: torch.Tensor,
                     noise: McNoise, gp_samples: int):
    """Factorised estimator of the heteroscedastic softmax predictive and its decomposition.

    Inputs already divided by tau: ``mu [B,K]`` location, ``gp_scale [B]`` std of the GP draw,
    ``v [B,K,R]`` loadings (or None), ``diag_scale [B,K]`` diagonal het std. With the GP part
    ``x_i = gp_scale * xi_i`` and the location plus het draw ``y_j = mu + v noise.factor_j +
    diag_scale * noise.diag_j``:

    * ``probs = (1/S) sum_s softmax(y_s + gp_scale * noise.gp_s)``: S independent joint samples,
      the paper's plain estimator in distribution (``~ N(mu, V V^T + diag(gp^2 + diag^2))``);
    * the decomposition on the crossed grid of the S_f antithetic GP draws ``xi_i``
      (:func:`grid_gp_noise`) x all S het draws: ``p_i = (1/S) sum_j softmax(x_i + y_j)``,
      ``total = H[mean_i p_i]``, ``aleatoric = mean_i H[p_i]``. Because
      ``exp(x_i + y_j) = a_i * b_j`` elementwise, the grid needs no S_f x S softmaxes:
      ``Z = a b^T`` and ``p_i = a_i * ((1/Z_i) b) / S`` are two matrix products
      (``[S_f,K] x [K,S]``, ``[S_f,S] x [S,K]``) per sample, and S_f + 2S rows of exponentials
      instead of S_f * S.

    The het draws are processed in blocks of :func:`block_rows` (a function of S and K only), so
    the work tensors stay in the L2 cache and a sample's arithmetic does not depend on the batch.
    Returns ``(probs [B,K], log_probs [B,K], total [B], aleatoric [B])`` in the dtype of ``mu``.
    Samples whose grid normaliser ``Z`` underflows (the GP and het factors' peaks more than ~46
    nats apart in float32) are recomputed in float64, and in the log domain
    (:func:`het_softmax_plain`) if that underflows too."""
    b_all, k = mu.shape
    s = noise.gp.shape[0]
    tiny = 1e-20 if mu.dtype != torch.float64 else 1e-280
    sb = block_rows(s, k)
    xg = grid_gp_noise(noise, gp_samples)
    sf = xg.shape[0]
    probs, totals, ales = [], [], []
    for sl in _batch_chunks(b_all, sb * k):
        m, g, dsc = mu[sl], gp_scale[sl], diag_scale[sl]
        vt = None if v is None else v[sl].transpose(1, 2)  # [b,R,K]
        b = m.shape[0]
        gg = g[:, None, None]
        a = xg * gg  # [b,Sf,K] GP factors exp(x_i - max_k x_i)
        a = a.sub_(a.amax(-1, keepdim=True)).exp_()
        p_bar = m.new_zeros(b, 1, k)
        acc = m.new_zeros(b, sf, k)
        zmin = m.new_full((b,), math.inf)
        for j in range(0, s, sb):  # blocks of het draws
            je = min(s, j + sb)
            y = torch.addcmul(m[:, None, :], dsc[:, None, :], noise.diag[j:je])  # [b,sb,K]
            if vt is not None:
                y = y.baddbmm_(noise.factor[j:je].expand(b, -1, -1), vt)
            y = y.sub_(y.amax(-1, keepdim=True))  # one shift serves both exponentials
            # joint samples y_s + x_s -> p_bar (|x_s| <= gp_scale * max|xi|: no overflow)
            e = torch.addcmul(y, noise.gp[j:je], gg).exp_()
            p_bar.baddbmm_(e.sum(-1, keepdim=True).mul_(s).reciprocal_().transpose(1, 2), e)
            # crossed grid: Z_ij = a_i . b_j, acc_i += sum_j b_j / (S Z_ij)
            bf = y.exp_()
            z = torch.bmm(a, bf.transpose(1, 2))  # [b,Sf,sb]
            zmin = torch.minimum(zmin, z.amin((1, 2)))
            acc.baddbmm_(z.mul_(s).reciprocal_(), bf)
        p_i = acc.mul_(a)  # [b,Sf,K] the noise-marginal likelihood of GP draw i
        ale = softmax_entropy(p_i).mean(1)
        tot = softmax_entropy(p_i.mean(1))
        p_bar = p_bar.squeeze(1)
        bad = ~(zmin >= tiny) | ~torch.isfinite(tot) | ~torch.isfinite(ale) | ~torch.isfinite(p_bar).all(-1)
        if bool(bad.any()):  # exp under/overflow in this dtype: redo those samples safely
            idx = bad.nonzero().squeeze(1)
            args = (m[idx], g[idx], None if v is None else v[sl][idx], dsc[idx])
            if mu.dtype != torch.float64:
                d64 = [None if t is None else t.double() for t in args]
                p2, _, t2, a2 = het_softmax_fast(*d64, noise.to(mu.device, torch.float64), sf)
            else:
                p2, _, t2, a2 = het_softmax_plain(*args, noise, sf, split_joint=True)
            p_bar = p_bar.index_copy(0, idx, p2.to(p_bar.dtype))
            tot, ale = tot.index_copy(0, idx, t2.to(tot.dtype)), ale.index_copy(0, idx, a2.to(ale.dtype))
        probs.append(p_bar)
        totals.append(tot)
        ales.append(ale)
    p = torch.cat(probs)
    return p, torch.log(p.clamp_min(torch.finfo(p.dtype).tiny)), torch.cat(totals), torch.cat(ales)


def het_softmax_plain(mu: torch.Tensor, gp_scale: torch.Tensor, v: torch.Tensor | None, diag_scale: torch.Tensor,
                      noise: McNoise, gp_samples: int, probs_only: bool = False, split_joint: bool = False):
    """The paper's plain estimator (reference; slow): ``probs = (1/S) sum_s softmax(u_s)`` with
    ``u_s = mu + v noise.factor_s + sqrt(gp_scale^2 + diag_scale^2) * noise.gp_s`` (one
    diagonal draw, as edward2 samples it), and the decomposition on the explicit grid
    ``softmax(x_i + y_j)`` (``i < S_f``, ``j < S``; same draws as :func:`het_softmax_fast`),
    all in the log domain. Same inputs and returns as :func:`het_softmax_fast`.
    ``split_joint=True``: the joint samples of :func:`het_softmax_fast` instead
    (``mu + gp noise.gp_s + v noise.factor_s + diag noise.diag_s``; its safe fallback)."""
    b_all, k = mu.shape
    s = noise.gp.shape[0]
    log_s = math.log(s)
    xg = grid_gp_noise(noise, gp_samples)
    logps, totals, ales = [], [], []
    for sl in _chunks(b_all, s * k):
        m, g, dsc = mu[sl], gp_scale[sl], diag_scale[sl]
        b = m.shape[0]
        low = None if v is None else torch.bmm(noise.factor.expand(b, -1, -1), v[sl].transpose(1, 2))  # [b,S,K]
        if split_joint:
            u = m[:, None, :] + g[:, None, None] * noise.gp + dsc[:, None, :] * noise.diag
        else:
            joint_sd = torch.sqrt(g[:, None].square() + dsc.square())  # [b,K]
            u = m[:, None, :] + joint_sd[:, None, :] * noise.gp
        if low is not None:
            u = u + low
        logps.append(torch.logsumexp(F.log_softmax(u, -1), 1) - log_s)
        del u
        if probs_only:
            continue
        y = dsc[:, None, :] * noise.diag
        if low is not None:
            y = y + low
        # p_i = (1/S) sum_j softmax(x_i + y_j), one GP draw x_i at a time
        p_i = torch.stack([(torch.logsumexp(F.log_softmax((m + g[:, None] * x)[:, None, :] + y, -1), 1) - log_s).exp()
                           for x in xg], 1)  # [b,Sf,K]
        ales.append(softmax_entropy(p_i).mean(1))
        totals.append(softmax_entropy(p_i.mean(1)))
    log_p = torch.cat(logps)
    if probs_only:
        return log_p.exp(), log_p, None, None
    return log_p.exp(), log_p, torch.cat(totals), torch.cat(ales)


# ----------------------------------------------------------------------------- multilabel

def _log_q_terms(u: torch.Tensor, dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(log mean sigmoid(u), log mean sigmoid(-u))`` along ``dim``, stably."""
    ls = F.logsigmoid(u)
    n = math.log(u.shape[dim])
    return torch.logsumexp(ls, dim) - n, torch.logsumexp(ls - u, dim) - n


def het_sigmoid_fast(mu: torch.Tensor, gp_scale: torch.Tensor, het_sd: torch.Tensor, num_nodes: int,
                     gp_nodes: int, het_nodes: int):
    """Per-anchor Bernoulli predictive and decomposition by deterministic quadrature.

    Inputs divided by tau: ``mu [B,K]``, ``gp_scale [B]`` GP std, ``het_sd [B,K]`` marginal het
    std ``sqrt((V V^T)_kk + diag_k^2)``. A per-anchor quantity depends only on the anchor's 1-d
    marginals, so: ``q_bar_k = E sigmoid(mu_k + sqrt(gp^2 + het_sd_k^2) z)`` with ``num_nodes``
    :func:`quantile_nodes` (error O(1/N), <= that of N MC samples), and the decomposition on
    ``gp_nodes x het_nodes`` product nodes: ``q_k(f_n) = mean_m sigmoid(mu_k + gp z_n +
    het_sd_k z_m)``. No random numbers. Returns ``(probs, logits, total, aleatoric)`` (the
    entropies averaged over anchors)."""
    dt = mu.dtype
    zn = quantile_nodes(num_nodes, dt, mu.device)
    zf = quantile_nodes(gp_nodes, dt, mu.device)
    ze = quantile_nodes(het_nodes, dt, mu.device)
    b_all, k = mu.shape
    logits, probs, totals, ales = [], [], [], []
    for sl in _chunks(b_all, k * max(num_nodes, gp_nodes * het_nodes)):
        m, g, hs = mu[sl], gp_scale[sl], het_sd[sl]
        sd = torch.sqrt(g[:, None].square() + hs.square())
        lq, l1q = _log_q_terms(m[..., None] + sd[..., None] * zn, -1)
        logits.append(lq - l1q)
        probs.append(lq.exp())
        # [b, Nf, K, Ne]
        u = (m[:, None, :, None] + g[:, None, None, None] * zf[None, :, None, None]) + hs[:, None, :, None] * ze
        q_f = torch.sigmoid(u).mean(-1)  # [b,Nf,K]
        ales.append(bernoulli_entropy(q_f).mean((1, 2)))
        totals.append(bernoulli_entropy(q_f.mean(1)).mean(-1))
    return torch.cat(probs), torch.cat(logits), torch.cat(totals), torch.cat(ales)


def het_sigmoid_plain(mu: torch.Tensor, gp_scale: torch.Tensor, v: torch.Tensor | None, diag_scale: torch.Tensor,
                      noise: McNoise, gp_samples: int):
    """Plain MC (reference; slow): ``q_bar = (1/S) sum_s sigmoid(u_s)`` with the paper's joint
    draws ``u_s = mu + v noise.factor_s + sqrt(gp^2 + diag^2) noise.gp_s``, and the nested grid
    ``q_k(f_i) = (1/S) sum_j sigmoid(x_ik + y_jk)`` (``i < S_f``; the draws of the multiclass
    estimators). Inputs as :func:`het_softmax_plain`; returns ``(probs, logits, total, aleatoric)``."""
    b_all, k = mu.shape
    s = noise.gp.shape[0]
    xg = grid_gp_noise(noise, gp_samples)
    sf = xg.shape[0]
    logits, probs, totals, ales = [], [], [], []
    for sl in _chunks(b_all, s * k):
        m, g, dsc = mu[sl], gp_scale[sl], diag_scale[sl]
        b = m.shape[0]
        low = None if v is None else torch.bmm(noise.factor.expand(b, -1, -1), v[sl].transpose(1, 2))
        u = m[:, None, :] + torch.sqrt(g[:, None].square() + dsc.square())[:, None, :] * noise.gp
        if low is not None:
            u = u + low
        lq, l1q = _log_q_terms(u, 1)
        logits.append(lq - l1q)
        probs.append(lq.exp())
        y = dsc[:, None, :] * noise.diag
        if low is not None:
            y = y + low
        q_f = torch.stack([torch.sigmoid((m + g[:, None] * xg[i])[:, None, :] + y).mean(1)
                           for i in range(sf)], 1)  # [b,Sf,K]
        ales.append(bernoulli_entropy(q_f).mean((1, 2)))
        totals.append(bernoulli_entropy(q_f.mean(1)).mean(-1))
    return torch.cat(probs), torch.cat(logits), torch.cat(totals), torch.cat(ales)


# ----------------------------------------------------------------------------- GP only (SNGP)

def gp_softmax_mc(mu: torch.Tensor, gp_scale: torch.Tensor, noise: McNoise):
    """SNGP (no heteroscedastic noise): ``f_s = mu + gp_scale * noise.gp_s`` (inputs divided by
    tau), the likelihood ``softmax(f_s)`` itself. Returns ``(p_bar [B,K], total = H[p_bar] [B],
    aleatoric = (1/S) sum_s H[softmax(f_s)] [B])``, in blocks of draws."""
    b_all, k = mu.shape
    s = noise.gp.shape[0]
    sb = block_rows(s, k)
    probs, totals, ales = [], [], []
    for sl in _batch_chunks(b_all, sb * k):
        m, g = mu[sl], gp_scale[sl]
        b = m.shape[0]
        p_bar = m.new_zeros(b, 1, k)
        ent = m.new_zeros(b)
        for j in range(0, s, sb):
            je = min(s, j + sb)
            f = torch.addcmul(m[:, None, :], noise.gp[j:je], g[:, None, None])  # [b,sb,K]
            f = f.sub_(f.amax(-1, keepdim=True))
            e = f.exp()
            z = e.sum(-1)  # [b,sb]
            # H[softmax(f)] = log Z - sum_k e_k f_k / Z
            ent += (z.log() - (e * f).sum(-1) / z).sum(-1)
            p_bar.baddbmm_(z.mul(s).reciprocal_()[:, None, :], e)
        p = p_bar.squeeze(1)
        probs.append(p)
        totals.append(softmax_entropy(p))
        ales.append(ent / s)
    return torch.cat(probs), torch.cat(totals), torch.cat(ales)


def gp_sigmoid_quadrature(mu: torch.Tensor, gp_scale: torch.Tensor, num_nodes: int):
    """Per-anchor Bernoulli decomposition of ``q_k(f) = sigmoid(f_k)``,
    ``f_k ~ N(mu_k, gp_scale^2)`` (inputs divided by tau), on ``num_nodes`` quantile nodes:
    ``(q_bar [B,K], total [B], aleatoric [B])`` (entropies averaged over anchors)."""
    z = quantile_nodes(num_nodes, mu.dtype, mu.device)
    b_all, k = mu.shape
    probs, totals, ales = [], [], []
    for sl in _batch_chunks(b_all, k * num_nodes):
        q = torch.sigmoid(mu[sl, :, None] + gp_scale[sl, None, None] * z)  # [b,K,N]
        ales.append(bernoulli_entropy(q).mean((1, 2)))
        qb = q.mean(-1)
        probs.append(qb)
        totals.append(bernoulli_entropy(qb).mean(-1))
    return torch.cat(probs), torch.cat(totals), torch.cat(ales)
