"""Informative priors: the quadratic Laplace penalty, persistence with checked hashes, init, chaining."""

import json

import numpy as np
import pytest
import torch

from model.network import AnchorClassifier
from model.priors import Prior, PriorError, PriorPenalty, init_from_prior


def _model(head="hetsngp", seed=0, **kw):
    torch.manual_seed(seed)
    return AnchorClassifier("tiny", hidden_dim=8, head=head, num_classes=4, sn_bound=2.0,
                            head_kwargs={"num_features": 16, "train_mc_samples": 4, "test_mc_samples": 8,
                                         **kw} if head == "hetsngp" else kw)


def _stage(model, steps=2, task="multilabel"):
    x, s = torch.rand(6, 3, 16, 16), torch.randn(6, 3)
    model.train()
    model.reset_precision()
    for _ in range(steps):
        model(x, s, task=task)
    return model


def _prior(model, tasks=("drivability",)):
    return Prior.from_model(_stage(model), tasks=list(tasks), data_hashes={"train": "abc123"})


def test_penalty_is_quadratic_with_the_formula_gradient():
    model = _model(seed=1)
    prior = _prior(model)
    with torch.no_grad():  # an SPD, non-diagonal precision, as after a stage
        a = torch.randn(16, 16)
        prior.precision = a @ a.T + torch.eye(16)
    other = _model(seed=2)
    init_from_prior(other, prior, init_weights=False)  # same RFF, different weights
    lam_gp, lam_nn, n = 35.0, 2.8, 321
    pen = PriorPenalty(prior, lambda_gp=lam_gp, lambda_nn=lam_nn, n_train=n)
    beta = other.head.gp.beta.weight
    terms = pen.terms(other)
    delta = (beta - prior.beta).detach().double().numpy()  # [K, D]
    P = prior.precision.double().numpy()
    ref_gp = 0.5 * lam_gp / n * np.trace(delta @ P @ delta.T)
    assert float(terms["gp"].detach()) == pytest.approx(ref_gp, rel=1e-5)
    theta = dict(other.feature_extractor.named_parameters())
    ref_nn = 0.5 * lam_nn / n * sum(float(((p.detach() - prior.feature_extractor[k]) ** 2).sum()) for k, p in theta.items())
    assert float(terms["nn"].detach()) == pytest.approx(ref_nn, rel=1e-5)
    # gradient: lambda/N * Sigma~^{-1} (beta - beta~) per class (autograd vs formula)
    other.zero_grad()
    pen(other).backward()
    np.testing.assert_allclose(beta.grad.double().numpy(), lam_gp / n * delta @ P, rtol=1e-4, atol=1e-7)
    for k, p in theta.items():
        np.testing.assert_allclose(p.grad.numpy(), lam_nn / n * (p - prior.feature_extractor[k]).detach().numpy(), rtol=1e-4, atol=1e-7)
    # quadratic: scaling the deviation by t scales the GP term by t^2 (the reference's is t^4)
    with torch.no_grad():
        beta.copy_(prior.beta + 3.0 * (beta - prior.beta))
    assert float(pen.terms(other)["gp"].detach()) == pytest.approx(9 * ref_gp, rel=1e-4)
    # and zero at the prior mode; no prior on the het parameters
    init_from_prior(other, prior)
    t = pen.terms(other)
    assert float(t["gp"].detach()) == 0.0 and float(t["nn"].detach()) == 0.0
    assert other.head.factor.weight.grad is None


def test_save_load_roundtrip_and_checked_hashes(tmp_path):
    prior = _prior(_model())
    d = prior.save(tmp_path / "prior")
    loaded = Prior.load(d, expected_config_hash=prior.config_hash, expected_data_hashes={"train": "abc123"})
    assert torch.equal(loaded.beta, prior.beta) and torch.equal(loaded.precision, prior.precision)
    assert torch.equal(loaded.rff_weight, prior.rff_weight) and loaded.tasks == ["drivability"]
    assert loaded.feature_extractor.keys() == prior.feature_extractor.keys()
    with pytest.raises(PriorError, match="trained on data"):
        Prior.load(d, expected_data_hashes={"train": "other"})
    with pytest.raises(PriorError, match="made with config"):
        Prior.load(d, expected_config_hash="0" * 64)
    # a replaced tensor file is detected
    raw = bytearray((d / "prior.pt").read_bytes())
    raw[-10] ^= 0xFF
    (d / "prior.pt").write_bytes(bytes(raw))
    with pytest.raises(PriorError, match="corrupt"):
        Prior.load(d)
    with pytest.raises(PriorError, match="no prior"):
        Prior.load(tmp_path / "missing")
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "prior.pt").write_bytes(b"x")
    (tmp_path / "bad" / "prior.json").write_text(json.dumps({"format_version": 99}))
    with pytest.raises(PriorError, match="format"):
        Prior.load(tmp_path / "bad")


def test_prior_needs_gp_head_and_data():
    with pytest.raises(PriorError, match="GP head"):
        Prior.from_model(_model("softmax"), tasks=["x"])
    m = _model()
    m.reset_precision()
    with pytest.raises(PriorError, match="no data"):
        Prior.from_model(m, tasks=["x"])


def test_init_from_prior_vs_scratch_and_precision_start():
    prior = _prior(_model(seed=3))
    fresh = _model(seed=4)
    het_before = fresh.head.factor.weight.clone()
    init_from_prior(fresh, prior, gamma_gp=0.5)
    assert torch.equal(fresh.head.gp.beta.weight, prior.beta)
    assert all(torch.equal(v, prior.feature_extractor[k]) for k, v in fresh.feature_extractor.state_dict().items())
    assert torch.equal(fresh.head.factor.weight, het_before)  # het parameters: no prior, fresh
    assert torch.allclose(fresh.head.gp.precision, 0.5 * prior.precision)  # eq. 3 start
    scratch = _model(seed=5)
    w_before = scratch.feature_extractor.hidden.weight.clone()
    init_from_prior(scratch, prior, init_weights=False)
    assert torch.equal(scratch.feature_extractor.hidden.weight, w_before)
    assert torch.equal(scratch.head.gp.rff_weight, prior.rff_weight)  # RFF always shared
    # a model with other random features cannot use the penalty
    with pytest.raises(PriorError, match="random Fourier features"):
        PriorPenalty(prior, lambda_gp=1.0, lambda_nn=0.0, n_train=10)(_model(seed=6))


def test_chained_priors_accumulate_precision():
    """Task 1 -> prior 1; task 2 starts at gamma P1 and adds its own data: P2 = gamma P1 + sum phi phi^T."""
    m1 = _model(seed=7, precision_weight="gaussian")
    p1 = _prior(m1, tasks=["drivability"])
    m2 = _model(seed=8, precision_weight="gaussian")
    init_from_prior(m2, p1, gamma_gp=0.9)
    m2.train()
    x, s = torch.rand(5, 3, 16, 16), torch.randn(5, 3)
    m2(x, s, task="multilabel")
    # features as seen in that training forward (BN in training mode, weights not yet stepped)
    m2_copy = _model(seed=8, precision_weight="gaussian")
    init_from_prior(m2_copy, p1, gamma_gp=0.9)
    m2_copy.train()
    phi = m2_copy.head.gp.features(m2_copy.features(x, s)).detach()
    p2 = Prior.from_model(m2, tasks=p1.tasks + ["stop"])
    assert p2.tasks == ["drivability", "stop"]
    assert torch.allclose(p2.precision, 0.9 * p1.precision + phi.T @ phi, atol=1e-5)
