"""HetSNGP head: MC predictive vs quadrature, edward2 variance mixing, fresh noise, size.
(The uncertainty decomposition: test_decomposition.py; seeding and batch invariance of the
evaluation MC: test_mc_estimator.py.)"""


import numpy as np
import pytest
import torch

from model.heads import build_head


def _np(t):
    return t.detach().cpu().numpy().astype(np.float64)


def _sigmoid(x):
    return 1 / (1 + np.exp(-x))


def _gauss_expect_sigmoid(mean, var, tau, n=120):
    """E[sigmoid(z / tau)], z ~ N(mean, var), by Gauss-Hermite quadrature (exact to ~1e-12)."""
    x, w = np.polynomial.hermite_e.hermegauss(n)
    z = mean[..., None] + np.sqrt(var)[..., None] * x
    return (_sigmoid(z / tau) * w).sum(-1) / w.sum()


def _trained_head(K, **kw):
    torch.manual_seed(0)
    head = build_head("hetsngp", in_dim=6, num_classes=K, num_features=64, **kw).double()
    head.train()
    head(torch.randn(30, 6, dtype=torch.float64))  # accumulate a precision
    with torch.no_grad():  # make the noise scales and logits non-trivial
        head.gp.beta.weight.normal_(0, 3.0)
        head.diag.bias.fill_(0.5)
    return head.eval()


def test_eval_noise_is_edward2_mixture():
    head = _trained_head(4, num_factors=2, sngp_var_weight=0.1, het_var_weight=0.2)
    h = torch.randn(5, 6, dtype=torch.float64)
    phi, mu, v, diag, var = head.noise_parameters(h)
    d = torch.nn.functional.softplus(head.diag(h)) + 1e-3
    gp_var = ((_np(phi) @ np.linalg.inv(_np(head.gp.precision))) * _np(phi)).sum(-1)
    np.testing.assert_allclose(_np(var), gp_var, atol=1e-9)
    np.testing.assert_allclose(_np(diag), np.sqrt(0.2 * _np(d) ** 2 + 0.1 * gp_var[:, None]), atol=1e-12)
    head.train()
    _, _, _, diag_train, var_train = head.noise_parameters(h)
    assert var_train is None
    np.testing.assert_allclose(_np(diag_train), _np(d), atol=1e-12)
    # the sampled utilities have covariance V V^T + diag(diag^2)
    torch.manual_seed(1)
    u = head.sample_utilities(mu[:1], v[:1], diag[:1], 40000)[:, 0]
    cov = np.cov(_np(u).T)
    ref = _np(v[0]) @ _np(v[0]).T + np.diag(_np(diag[0]) ** 2)
    np.testing.assert_allclose(cov, ref, atol=0.05 * np.abs(ref).max())


@pytest.mark.parametrize("task", ["multiclass", "multilabel"])
def test_mc_predictive_converges_like_one_over_sqrt_S(task):
    """K = 2 softmax is sigmoid((u1-u2)/tau): a 1-d Gaussian integral, likewise each Bernoulli."""
    tau = 1.25
    head = _trained_head(2, num_factors=1, temperature=tau)
    h = torch.randn(300, 6, dtype=torch.float64)
    _, mu, v, diag, _ = head.noise_parameters(h)
    mu, v, diag = _np(mu), _np(v), _np(diag)
    cov = np.einsum("bkr,bjr->bkj", v, v) + np.einsum("bk,kj->bkj", diag**2, np.eye(2))
    if task == "multiclass":
        a = np.array([1.0, -1.0])
        ref = _gauss_expect_sigmoid(mu @ a, np.einsum("k,bkj,j->b", a, cov, a), tau)
    else:
        ref = _gauss_expect_sigmoid(mu, np.einsum("bkk->bk", cov), tau)
    errs = {}
    for S in (16, 256, 4096):
        # the evaluation noise is shared by the batch (common random numbers): one seed's errors
        # are correlated across inputs, so the RMS error is taken over inputs and 6 seeds
        e = []
        for seed in range(6):
            out = head.predict(h, task=task, num_samples=S, seed=seed, estimator="plain", gp_samples=2)
            got = _np(out.probs[:, 0] if task == "multiclass" else out.probs)
            e.append((got - ref) ** 2)
        errs[S] = np.sqrt(np.mean(e))
    # 16x more samples -> 4x smaller RMS error; allow a factor-2 slack either way
    assert 2.0 < errs[16] / errs[256] < 8.0, errs
    assert 2.0 < errs[256] / errs[4096] < 8.0, errs
    assert errs[4096] < 0.01
    if task == "multilabel":  # the default multilabel estimator: quadrature, error << MC's
        got = _np(head.predict(h, task=task, num_samples=1000).probs)
        assert np.sqrt(np.mean((got - ref) ** 2)) < 1e-3


def test_logits_are_log_mean_probs_and_loss_is_minus_log_pbar():
    head = _trained_head(5, num_factors=3)
    h = torch.randn(4, 6, dtype=torch.float64)
    out = head(h, num_samples=50)  # evaluation forward = predict(seed=eval_seed)
    pred = head.predict(h, num_samples=50, seed=head.eval_seed)
    np.testing.assert_array_equal(_np(out.probs), _np(pred.probs))
    # p_bar from the seed's noise: u_s = mu + V eps_R,s + sqrt(w_sngp s2) xi_s + sqrt(w_het) d zeta_s
    from model.heads import mc_noise

    nz = mc_noise(head.eval_seed, 50, 5, 3, dtype=torch.float64)
    phi, mu, v, _, var = head.noise_parameters(h)
    d = torch.nn.functional.softplus(head.diag(h)) + 1e-3
    u = (mu[:, None] + torch.einsum("bkr,sr->bsk", v, nz.factor) + (0.1 * var).sqrt()[:, None, None] * nz.gp
         + 0.2**0.5 * d[:, None] * nz.diag) / head.temperature
    pbar = torch.softmax(u, -1).mean(1)
    np.testing.assert_allclose(_np(out.probs), _np(pbar), atol=1e-12)
    np.testing.assert_allclose(_np(torch.softmax(out.logits, -1)), _np(pbar), atol=1e-12)
    y = torch.tensor([0, 1, 2, 3])
    nll = torch.nn.functional.cross_entropy(out.logits, y)
    np.testing.assert_allclose(float(nll.detach()), float(-pbar[torch.arange(4), y].log().mean().detach()), atol=1e-12)
    np.testing.assert_allclose(_np(out.epistemic), _np(head.gp.variance(head.gp.features(h))), atol=1e-12)
    # mutual information on the decomposition grid: the 64 antithetic GP draws x the 50 het draws
    xi = torch.cat([nz.gp[:32], -nz.gp[:32]])  # [Sf, K]
    eps = torch.einsum("bkr,sr->bsk", v, nz.factor) + 0.2**0.5 * d[:, None] * nz.diag  # [B, S, K]
    f = mu[:, None, None] + (0.1 * var).sqrt()[:, None, None, None] * xi[None, :, None]  # [B, Sf, 1, K]
    p_i = torch.softmax((f + eps[:, None]) / head.temperature, -1).mean(2)  # [B, Sf, K]
    ent = lambda p: -(p * p.log()).sum(-1)  # noqa: E731
    np.testing.assert_allclose(_np(out.details["mutual_information"]), _np(ent(p_i.mean(1)) - ent(p_i).mean(1)),
                               atol=1e-10)
    # training forward: -log p_bar of fresh joint samples, aleatoric = H[p_bar] (no GP draws)
    head.train()
    torch.manual_seed(7)
    tr = head(h, num_samples=50)
    torch.manual_seed(7)
    _, mu, v, diag, _ = head.noise_parameters(h)
    pb = torch.softmax(head.sample_utilities(mu, v, diag, 50) / head.temperature, -1).mean(0)
    np.testing.assert_allclose(_np(tr.probs), _np(pb), atol=1e-12)
    np.testing.assert_allclose(_np(tr.aleatoric), _np(-(pb * pb.log()).sum(-1)), atol=1e-10)


def test_noise_is_fresh_every_step_and_seeded():
    head = _trained_head(4, num_factors=2).train()
    h = torch.randn(3, 6, dtype=torch.float64)
    torch.manual_seed(0)
    a = head(h).logits
    b = head(h).logits
    assert not torch.allclose(a, b)
    torch.manual_seed(0)
    assert torch.equal(head(h).logits, a)


def test_paper_preset_parameter_count_is_small():
    head = build_head("hetsngp", in_dim=4096, num_classes=415, num_features=1024, num_factors=10)
    n = sum(p.numel() for p in head.parameters())
    assert n <= 30_000_000, n
    # factor loadings 4096*4150 + 4150, diagonal 4096*415 + 415, beta 1024*415, LayerNorm 2*4096
    assert n == 4096 * 4150 + 4150 + 4096 * 415 + 415 + 1024 * 415 + 2 * 4096
