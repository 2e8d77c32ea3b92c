"""The random-feature GP layer and the SNGP head against float64 numpy references (paper eq. 1, 3; app. A)."""

import math

import numpy as np
import pytest
import torch

from model.heads import build_head
from model.heads.gp import RandomFeatureGP


def _np(t):
    return t.detach().cpu().numpy().astype(np.float64)


def _softmax(x):
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def test_features_match_numpy_formula():
    torch.manual_seed(0)
    gp = RandomFeatureGP(7, 3, num_features=64, normalize_input=False, lengthscale=1.7).double()
    h = torch.randn(5, 7, dtype=torch.float64)
    ref = math.sqrt(2 / 64) * np.cos(_np(h) / 1.7 @ _np(gp.rff_weight).T + _np(gp.rff_bias))
    np.testing.assert_allclose(_np(gp.features(h)), ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("rff_init", ["gaussian", "orf"])
def test_rff_kernel_error_shrinks_with_D(rff_init):
    """phi(x)^T phi(x') -> exp(-||x - x'||^2 / (2 l^2)) (Bochner), error ~ 1/sqrt(D)."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(30, 6))
    ell = 2.0
    d2 = ((x[:, None] - x[None]) ** 2).sum(-1)
    k = np.exp(-d2 / (2 * ell**2))
    errs = []
    for D in (16, 256, 4096):
        e = []
        for seed in range(3):
            torch.manual_seed(seed)
            gp = RandomFeatureGP(6, 2, num_features=D, normalize_input=False, lengthscale=ell, rff_init=rff_init).double()
            phi = _np(gp.features(torch.from_numpy(x)))
            e.append(np.abs(phi @ phi.T - k).max())
        errs.append(np.mean(e))
    assert errs[0] > errs[1] > errs[2]
    assert errs[2] < 0.1
    assert errs[0] / errs[2] > 4  # 256x more features: ~16x smaller error expected, allow slack


@pytest.mark.parametrize("rule", ["max", "mean", "gaussian"])
def test_precision_is_closed_form_sum_and_resets_per_epoch(rule):
    torch.manual_seed(1)
    head = build_head("sngp", in_dim=8, num_classes=5, num_features=32, ridge=2.0, precision_weight=rule).double()
    nn_beta = torch.nn.init.normal_(head.gp.beta.weight, std=3.0)  # non-trivial probabilities
    del nn_beta
    head.train()
    batches = [torch.randn(6, 8, dtype=torch.float64) for _ in range(3)]

    def expected(bs):
        P = 2.0 * np.eye(32)
        for h in bs:
            phi = _np(head.gp.features(h))
            p = _softmax(phi @ _np(head.gp.beta.weight).T)
            if rule == "max":
                w = p.max(-1) * (1 - p.max(-1))
            elif rule == "mean":
                w = (p * (1 - p)).mean(-1)
            else:
                w = np.ones(len(p))
            P += (phi * w[:, None]).T @ phi
        return P

    for h in batches:
        head(h)
    np.testing.assert_allclose(_np(head.gp.precision), expected(batches), rtol=0, atol=1e-6)
    assert int(head.gp.n_accumulated) == 18
    # next epoch: reset, then only this epoch's batches count
    head.reset_precision()
    np.testing.assert_array_equal(_np(head.gp.precision), 2.0 * np.eye(32))
    head(batches[0])
    np.testing.assert_allclose(_np(head.gp.precision), expected(batches[:1]), rtol=0, atol=1e-6)
    # evaluation passes never accumulate
    head.eval()
    head(batches[1])
    np.testing.assert_allclose(_np(head.gp.precision), expected(batches[:1]), rtol=0, atol=1e-6)


def test_multilabel_precision_uses_bernoulli_curvature():
    torch.manual_seed(2)
    head = build_head("sngp", in_dim=4, num_classes=3, num_features=16, ridge=1.0).double().train()
    h = torch.randn(10, 4, dtype=torch.float64)
    head(h, task="multilabel")
    phi = _np(head.gp.features(h))
    q = 1 / (1 + np.exp(-(phi @ _np(head.gp.beta.weight).T)))
    w = (q * (1 - q)).mean(-1)
    np.testing.assert_allclose(_np(head.gp.precision), np.eye(16) + (phi * w[:, None]).T @ phi, atol=1e-6, rtol=0)


def test_gaussian_special_case_is_exact_bayesian_linear_regression():
    """w_i = 1, P0 = r I: the GP variance equals BLR's latent predictive variance, computed here
    independently in function space: k(x*,x*) - k*^T (K + I)^{-1} k*, k(a,b) = phi_a^T phi_b / r."""
    torch.manual_seed(3)
    r = 0.5
    head = build_head("sngp", in_dim=5, num_classes=2, num_features=40, ridge=r, precision_weight="gaussian").double()
    x_train = torch.randn(25, 5, dtype=torch.float64)
    head.train()
    head(x_train)
    head.eval()
    x_test = torch.randn(7, 5, dtype=torch.float64) * 2
    phi, phs = _np(head.gp.features(x_train)), _np(head.gp.features(x_test))
    K = phi @ phi.T / r
    ks = phi @ phs.T / r
    kss = (phs * phs).sum(-1) / r
    ref = kss - (ks * np.linalg.solve(K + np.eye(len(K)), ks)).sum(0)
    np.testing.assert_allclose(_np(head.gp.variance(torch.from_numpy(phs))), ref, rtol=1e-6, atol=1e-9)
    # the weight-space posterior covariance too
    np.testing.assert_allclose(_np(head.gp.covariance()), np.linalg.inv(r * np.eye(40) + phi.T @ phi), atol=1e-9)
    out = head(x_test)
    np.testing.assert_allclose(_np(out.epistemic), ref, rtol=1e-6, atol=1e-9)


def test_covariance_cached_and_invalidated():
    head = build_head("sngp", in_dim=4, num_classes=2, num_features=8).double()
    c1 = head.gp.covariance()
    assert head.gp.covariance() is c1
    head.train()
    head(torch.randn(3, 4, dtype=torch.float64))
    c2 = head.gp.covariance()
    assert c2 is not c1 and not torch.allclose(c1, c2)
    head.reset_precision()
    assert torch.allclose(head.gp.covariance(), torch.eye(8, dtype=torch.float64))


def test_mean_field_logits_and_temperature():
    torch.manual_seed(4)
    head = build_head("sngp", in_dim=6, num_classes=4, num_features=32, temperature=1.25).double()
    head.train()
    head(torch.randn(20, 6, dtype=torch.float64))
    head.eval()
    h = torch.randn(3, 6, dtype=torch.float64)
    out = head(h)
    phi = _np(head.gp.features(h))
    mu = phi @ _np(head.gp.beta.weight).T
    var = ((phi @ np.linalg.inv(_np(head.gp.precision))) * phi).sum(-1)
    ref = mu / np.sqrt(1 + math.pi / 8 * var)[:, None] / 1.25
    np.testing.assert_allclose(_np(out.logits), ref, atol=1e-9)
    np.testing.assert_allclose(_np(out.probs), _softmax(ref), atol=1e-9)
    ml = head(h, task="multilabel")
    np.testing.assert_allclose(_np(ml.probs), 1 / (1 + np.exp(-ref)), atol=1e-9)


@pytest.mark.parametrize("normalize_input", [False, True])
def test_epistemic_variance_grows_with_distance(normalize_input):
    """Distance awareness: the GP variance rises from the training cluster outwards."""
    torch.manual_seed(5)
    m = 16
    head = build_head("sngp", in_dim=m, num_classes=3, num_features=512, normalize_input=normalize_input,
                      lengthscale=None if normalize_input else 1.0).double().train()
    center = torch.randn(m, dtype=torch.float64)
    for _ in range(5):
        head(center + 0.1 * torch.randn(64, m, dtype=torch.float64))
    head.eval()
    direction = torch.randn(m, dtype=torch.float64)
    direction = direction / direction.norm()
    dists = torch.tensor([0.0, 0.5, 1.0, 2.0, 4.0, 8.0], dtype=torch.float64)
    h = center + dists[:, None] * direction * (math.sqrt(m) if normalize_input else 1.0)
    var = head(h).epistemic.detach().numpy()
    if normalize_input:  # LayerNorm maps rays to points: the variance still rises away from the data
        assert var[0] < 0.1 * var[-1] and var[-1] > 0.5
    else:
        assert np.all(np.diff(var[:4]) > 0), var  # rises monotonically ...
        assert var[0] < 0.05 and np.all(var[3:] > 0.85)  # ... to the prior variance k(x,x)/ridge ~ 1


def test_mc_predictive_matches_quadrature_and_mean_field_approximates_it():
    """K = 2: p_1 = E[sigmoid((f_1 - f_2)/T)], f_1 - f_2 ~ N(mu_1 - mu_2, 2 sigma^2)."""
    torch.manual_seed(6)
    kw = dict(in_dim=4, num_classes=2, num_features=32, temperature=1.25, ridge=0.2)
    mc = build_head("sngp", predictive="mc", mc_samples=20000, **kw).double()
    with torch.no_grad():
        mc.gp.beta.weight.normal_(0, 4.0)
    mf = build_head("sngp", **kw).double()
    mf.load_state_dict(mc.state_dict())
    mc.eval(), mf.eval()
    h = torch.randn(50, 4, dtype=torch.float64)
    phi = _np(mc.gp.features(h))
    mu = phi @ _np(mc.gp.beta.weight).T
    var = _np(mc.gp.variance(torch.from_numpy(phi)))
    x, w = np.polynomial.hermite_e.hermegauss(100)
    z = (mu[:, 0] - mu[:, 1])[:, None] + np.sqrt(2 * var)[:, None] * x
    ref = (1 / (1 + np.exp(-z / 1.25)) * w).sum(-1) / w.sum()
    out = mc(h)
    assert np.abs(_np(out.probs[:, 0]) - ref).max() < 0.01
    assert np.abs(_np(mf(h).probs[:, 0]) - ref).max() < 0.05  # the probit approximation
    np.testing.assert_allclose(_np(out.epistemic), var, atol=1e-12)
    assert (_np(out.details["mutual_information"]) > -1e-9).all()


def test_amplitude_scales_the_kernel_and_the_prior_variance():
    """amplitude a: phi_a = a phi_1 (same W, b), so the kernel is a^2 k and, with no data and
    ridge 1, the GP variance phi^T phi is a^2 times as large; one SGD step on beta moves the
    logit of its own input by lr * a^2 * ||phi_1||^2 * (p - y)."""
    torch.manual_seed(0)
    g1 = RandomFeatureGP(8, 3, num_features=512)
    torch.manual_seed(0)
    g4 = RandomFeatureGP(8, 3, num_features=512, amplitude=4.0)
    h = torch.randn(5, 8)
    phi1, phi4 = g1.features(h).detach(), g4.features(h).detach()
    torch.testing.assert_close(phi4, 4.0 * phi1)
    torch.testing.assert_close(g4.variance(phi4), 16.0 * g1.variance(phi1))
    for gp, a in ((g1, 1.0), (g4, 4.0)):
        gp.beta.weight.data.zero_()
        loss = torch.nn.functional.cross_entropy(gp(h[:1])[1], torch.tensor([0]))
        loss.backward()
        with torch.no_grad():
            gp.beta.weight -= 0.1 * gp.beta.weight.grad
            step = gp(h[:1])[1][0, 0]
        expected = 0.1 * a**2 * float(phi1[0].square().sum()) * (1 - 1 / 3)
        assert float(step) == pytest.approx(expected, rel=1e-5)
    with pytest.raises(ValueError, match="amplitude"):
        RandomFeatureGP(8, 3, amplitude=0.0)
