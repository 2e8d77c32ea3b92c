"""The meaning of the HetSNGP (and SNGP) uncertainty decomposition (Depeweg et al. 2018; the
heteroscedastic noise is part of the likelihood, Collier et al. 2021):

    p_f = E_eps softmax((f + eps) / tau),  total = H[E_f p_f],  aleatoric = E_f H[p_f],
    mutual information = total - aleatoric,  epistemic = sigma^2_GP.

Pinned by limiting cases (no GP variance; no het noise) and by a float64 brute force written
here from the formula, both on the head's own noise and on independent numpy draws."""

import math

import numpy as np
import pytest
import torch

from model.heads import build_head, mc_noise
from model.heads.predictive import McNoise, het_softmax_fast, het_softmax_plain

K, M = 6, 5


def _np(t):
    return t.detach().cpu().numpy().astype(np.float64)


def _softmax(x):
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def _ent(p):
    return -(np.where(p > 0, p * np.log(np.where(p > 0, p, 1.0)), 0.0)).sum(-1)


def _bent(q):
    return _ent(np.stack([q, 1 - q], -1))


def _head(num_factors=2, temperature=1.25, beta_std=2.0, diag_bias=0.5, **kw):
    torch.manual_seed(0)
    head = build_head("hetsngp", in_dim=M, num_classes=K, num_features=64, num_factors=num_factors,
                      temperature=temperature, **kw).double()
    head.train()
    head(torch.randn(30, M, dtype=torch.float64))  # accumulate a precision
    with torch.no_grad():
        head.gp.beta.weight.normal_(0, beta_std)
        head.diag.bias.fill_(diag_bias)
    return head.eval()


def _params(head, h):
    """(mu [B,K], sigma^2 [B], V [B,K,R] or None, d [B,K]) in numpy, from the head's layers."""
    _, mu, v, _, var = head.noise_parameters(h)
    d = torch.nn.functional.softplus(head.diag(h)) + head.min_scale
    return _np(mu), _np(var), None if v is None else _np(v), _np(d)


def _brute_force(head, h, noise, gp_draws):
    """The decomposition of the module docstring, one sample, one grid point at a time:
    GP draws f_i = mu + sqrt(w_sngp) sigma xi_i (rows of ``gp_draws``), het draws
    eps_j = V eps_R,j + sqrt(w_het) d zeta_j (rows j of ``noise``)."""
    mu, var, v, d = _params(head, h)
    tau, ws, wh = head.temperature, head.sngp_var_weight, head.het_var_weight
    xi, zeta, er = (_np(t) for t in (noise.gp, noise.diag, noise.factor))
    out = {"probs": [], "total": [], "aleatoric": []}
    for b in range(len(mu)):
        eps = math.sqrt(wh) * d[b] * zeta + (0.0 if v is None else er @ v[b].T)  # [S,K]
        g = math.sqrt(ws * var[b])
        out["probs"].append(_softmax((mu[b] + g * xi + eps) / tau).mean(0))  # S joint samples
        p_f = np.stack([_softmax((mu[b] + g * x + eps) / tau).mean(0) for x in gp_draws])
        out["total"].append(_ent(p_f.mean(0)))
        out["aleatoric"].append(_ent(p_f).mean())
    return {k: np.array(x) for k, x in out.items()}


def test_float64_matches_brute_force_on_the_same_draws():
    head = _head(num_factors=2)
    h = torch.randn(4, M, dtype=torch.float64)
    S, SF = 300, 10
    pred = head.predict(h, num_samples=S, seed=3, gp_samples=SF)
    noise = mc_noise(3, S, K, 2, dtype=torch.float64)
    xi = _np(noise.gp[:SF // 2])
    ref = _brute_force(head, h, noise, np.concatenate([xi, -xi]))  # antithetic GP draws
    np.testing.assert_allclose(_np(pred.probs), ref["probs"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(_np(pred.total), ref["total"], rtol=0, atol=1e-11)
    np.testing.assert_allclose(_np(pred.aleatoric), ref["aleatoric"], rtol=0, atol=1e-11)
    np.testing.assert_allclose(_np(pred.mutual_information), ref["total"] - ref["aleatoric"], rtol=0, atol=1e-11)
    assert pred.gp_samples == SF and pred.num_samples == S
    # the slow reference path of the module computes the same grid
    plain = head.predict(h, num_samples=S, seed=3, gp_samples=SF, estimator="plain")
    np.testing.assert_allclose(_np(plain.total), ref["total"], atol=1e-11)
    np.testing.assert_allclose(_np(plain.aleatoric), ref["aleatoric"], atol=1e-11)


def test_float64_matches_independent_nested_monte_carlo():
    """Independent numpy draws, 400 iid GP draws x 4000 het draws, vs the head's estimator."""
    head = _head(num_factors=2)
    h = torch.randn(3, M, dtype=torch.float64)
    rng = np.random.default_rng(0)
    S, SF = 4000, 400
    noise = McNoise(*(torch.from_numpy(rng.standard_normal(s)) for s in ((S, K), (S, K), (S, 2))))
    ref = _brute_force(head, h, noise, rng.standard_normal((SF, K)))
    pred = head.predict(h, num_samples=S, seed=11, gp_samples=64)
    assert np.abs(_np(pred.probs) - ref["probs"]).max() < 0.02
    assert np.abs(_np(pred.total) - ref["total"]).max() < 0.02
    assert np.abs(_np(pred.aleatoric) - ref["aleatoric"]).max() < 0.03
    mi_ref = ref["total"] - ref["aleatoric"]
    assert mi_ref.min() > 0.01  # a case with a real epistemic part
    np.testing.assert_allclose(_np(pred.mutual_information), mi_ref, rtol=0.15, atol=0.005)


@pytest.mark.parametrize("num_factors", [0, 2])
@pytest.mark.parametrize("task", ["multiclass", "multilabel"])
def test_no_gp_variance_no_mutual_information_and_aleatoric_rises_with_noise(task, num_factors):
    """sigma^2_GP -> 0 (w_sngp = 0): every GP draw is the mean, so MI = 0 exactly and all the
    entropy is aleatoric; scaling the het noise up raises it (the old joint-sample estimator
    let it fall and reported the growth as mutual information)."""
    ale, mi, tot = [], [], []
    h = torch.randn(5, M, dtype=torch.float64)
    for c in (0.25, 0.5, 1.0, 2.0, 4.0):
        head = _head(num_factors=num_factors, sngp_var_weight=0.0, het_var_weight=0.2 * c**2)
        if head.factor is not None:
            with torch.no_grad():
                head.factor.weight.mul_(c)
                head.factor.bias.fill_(0.3 * c)
        pred = head.predict(h, task=task, num_samples=1000, seed=0)
        ale.append(_np(pred.aleatoric))
        mi.append(_np(pred.mutual_information))
        tot.append(_np(pred.total))
    ale, mi, tot = np.array(ale), np.array(mi), np.array(tot)
    assert np.abs(mi).max() < 1e-9, mi
    np.testing.assert_allclose(ale, tot, atol=1e-9)
    assert (np.diff(ale, axis=0) > 0).all(), ale


@pytest.mark.parametrize("task", ["multiclass", "multilabel"])
def test_no_het_noise_aleatoric_is_mean_entropy_of_gp_draws_and_mi_rises(task):
    """No het noise (R = 0, w_het = 0): p_f = softmax(f / tau), so aleatoric = E_f H[softmax(f)]
    (the mean entropy of the GP draws around the mean logits), computed here by independent
    numpy MC / quadrature; the GP variance (epistemic) and the MI rise with the posterior
    covariance, scaled here by c."""
    h = torch.randn(4, M, dtype=torch.float64)
    mis, eps_ = [], []
    for c in (0.3, 1.0, 3.0, 10.0):
        head = _head(num_factors=0, het_var_weight=0.0, sngp_var_weight=1.0, beta_std=1.0)
        with torch.no_grad():
            head.gp.precision.div_(c)  # covariance x c
        pred = head.predict(h, task=task, num_samples=2000, seed=1, gp_samples=2000)
        mu, var, _, _ = _params(head, h)
        tau = head.temperature
        if task == "multiclass":
            f = np.random.default_rng(5).standard_normal((20000, K))
            ale_ref = np.array([_ent(_softmax((mu[b] + np.sqrt(var[b]) * f) / tau)).mean() for b in range(len(mu))])
            tol = 0.03  # MC: 2000 antithetic draws here, 20000 in the reference
        else:
            z, w = np.polynomial.hermite_e.hermegauss(150)
            w = w / w.sum()
            q = 1 / (1 + np.exp(-(mu[..., None] + np.sqrt(var)[:, None, None] * z) / tau))  # [B,K,N]
            ale_ref = (_bent(q) * w).sum(-1).mean(-1)
            tol = 2e-3
        np.testing.assert_allclose(_np(pred.aleatoric), ale_ref, rtol=0, atol=tol)
        np.testing.assert_allclose(_np(pred.epistemic), var, rtol=1e-12)
        mis.append(_np(pred.mutual_information))
        eps_.append(_np(pred.gp_variance))
    mis, eps_ = np.array(mis), np.array(eps_)
    assert (np.diff(eps_, axis=0) > 0).all()
    assert (np.diff(mis, axis=0) > 0).all(), mis
    assert mis[0].max() < mis[-1].min()


def test_multilabel_quadrature_matches_exact_integrals():
    """Per anchor: q_bar = E sigmoid(u / tau), u ~ N(mu, s2_f + s2_het); aleatoric = E_f H_b[
    E_eps sigmoid]; both by 150 x 150 Gauss-Hermite here, vs the head's quantile quadrature."""
    head = _head(num_factors=2, sngp_var_weight=0.5)
    h = torch.randn(4, M, dtype=torch.float64)
    pred = head.predict(h, task="multilabel")
    mu, var, v, d = _params(head, h)
    tau = head.temperature
    s2f = head.sngp_var_weight * var[:, None]
    s2h = (v**2).sum(-1) + head.het_var_weight * d**2
    z, w = np.polynomial.hermite_e.hermegauss(150)
    w = w / w.sum()
    sig = lambda x: 1 / (1 + np.exp(-x))  # noqa: E731
    qbar = (sig((mu[..., None] + np.sqrt(s2f + s2h)[..., None] * z) / tau) * w).sum(-1)
    q_f = (sig((mu[..., None, None] + np.sqrt(s2f)[..., None, None] * z[:, None] + np.sqrt(s2h)[..., None, None] * z)
               / tau) * w).sum(-1)  # [B,K,Nf]
    ale = (_bent(q_f) * w).sum(-1).mean(-1)
    tot = _bent((q_f * w).sum(-1)).mean(-1)
    np.testing.assert_allclose(_np(pred.probs), qbar, atol=2e-4)
    np.testing.assert_allclose(_np(torch.sigmoid(pred.logits)), qbar, atol=2e-4)
    np.testing.assert_allclose(_np(pred.aleatoric), ale, atol=2e-3)
    np.testing.assert_allclose(_np(pred.total), tot, atol=2e-3)
    np.testing.assert_allclose(_np(pred.mutual_information), tot - ale, rtol=0.1, atol=5e-4)
    # the plain MC option estimates the same quantities
    plain = head.predict(h, task="multilabel", estimator="plain", num_samples=4000, gp_samples=64)
    np.testing.assert_allclose(_np(plain.probs), qbar, atol=0.03)
    np.testing.assert_allclose(_np(plain.aleatoric), ale, atol=0.03)


def test_float32_agrees_with_float64():
    head = _head(num_factors=2)
    h = torch.randn(6, M, dtype=torch.float64)
    p64 = head.predict(h, seed=2)
    p32 = head.float().predict(h.float(), seed=2)
    for key in ("probs", "total", "aleatoric", "mutual_information"):
        np.testing.assert_allclose(_np(getattr(p32, key)), _np(getattr(p64, key)), atol=2e-5, err_msg=key)


def test_underflowing_grid_falls_back_to_float64():
    """Factor peaks ~300 nats apart: exp underflows in float32; the result is still the grid's."""
    torch.manual_seed(0)
    mu = torch.zeros(2, K, dtype=torch.float64)
    mu[:, 0] = 300.0
    mu[1] = 0.0  # a benign sample in the same batch
    g = torch.tensor([60.0, 1.0], dtype=torch.float64)
    v = torch.randn(2, K, 2, dtype=torch.float64) * 40
    dsc = torch.full((2, K), 30.0, dtype=torch.float64)
    noise = mc_noise(0, 200, K, 2, dtype=torch.float64)
    ref = het_softmax_plain(mu, g, v, dsc, noise, 16, split_joint=True)
    got = het_softmax_fast(*(t.float() for t in (mu, g, v, dsc)), mc_noise(0, 200, K, 2), 16)
    for r, x in zip(ref, got, strict=True):
        assert torch.isfinite(x).all()
        np.testing.assert_allclose(_np(x), _np(r), atol=1e-4)


def test_sngp_decomposition():
    """SNGP: likelihood softmax(f / T); MI >= 0, rising with the covariance; aleatoric = mean
    entropy of the GP draws; the MC predictive uses the same seeded draws."""
    torch.manual_seed(0)
    head = build_head("sngp", in_dim=M, num_classes=K, num_features=64, predictive="mc", mc_samples=4000,
                      temperature=1.25).double()
    head.train()
    head(torch.randn(30, M, dtype=torch.float64))
    head.eval()
    with torch.no_grad():
        head.gp.beta.weight.normal_(0, 2.0)
    h = torch.randn(4, M, dtype=torch.float64)
    mis = []
    for c in (0.5, 2.0, 8.0):
        with torch.no_grad():
            head.gp.precision.div_(c)
        pred = head.predict(h, seed=0)
        phi = head.gp.features(h)
        mu, var = _np(head.gp.beta(phi)), _np(head.gp.variance(phi))
        xi = _np(mc_noise(0, 4000, K, 0, dtype=torch.float64).gp)
        ps = np.stack([_softmax((mu[b] + np.sqrt(var[b]) * xi) / 1.25) for b in range(4)])  # [B,S,K]
        np.testing.assert_allclose(_np(pred.probs), ps.mean(1), atol=1e-12)
        np.testing.assert_allclose(_np(pred.aleatoric), _ent(ps).mean(1), atol=1e-10)
        np.testing.assert_allclose(_np(pred.total), _ent(ps.mean(1)), atol=1e-10)
        mis.append(_np(pred.mutual_information))
    assert (np.diff(np.array(mis), axis=0) > 0).all()
    out = head(h)
    np.testing.assert_allclose(_np(out.details["mutual_information"]), mis[-1], atol=1e-12)
    np.testing.assert_allclose(_np(out.aleatoric), _np(head.predict(h).aleatoric), atol=1e-12)
