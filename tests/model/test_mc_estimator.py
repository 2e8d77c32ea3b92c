"""The evaluation-time MC of the GP heads is a function of (weights, input, seed): seeded,
bit-identical on repeat, independent of the batch (size and neighbours) and of the torch thread
count up to float rounding; the fast estimator is at least as accurate as the paper's plain
1000-sample estimator."""

import numpy as np
import pytest
import torch

from model.heads import build_head, mc_noise
from model.heads.predictive import het_softmax_plain

FIELDS = ("probs", "logits", "total", "aleatoric", "mutual_information", "gp_variance")


def _np(t):
    return t.detach().cpu().numpy().astype(np.float64)


def _head(kind="hetsngp", K=415, m=32, dtype=torch.float32, **kw):
    torch.manual_seed(0)
    extra = dict(num_factors=4, temperature=1.25) if kind == "hetsngp" else dict(predictive="mc", mc_samples=1000)
    head = build_head(kind, in_dim=m, num_classes=K, num_features=128, amplitude=3.0, **{**extra, **kw}).to(dtype)
    head.train()
    head(torch.randn(64, m, dtype=dtype))
    with torch.no_grad():
        head.gp.beta.weight.normal_(0, 0.3)
    return head.eval()


def _pred(head, h, **kw):
    with torch.no_grad():
        return head.predict(h, **kw)


@pytest.mark.parametrize("kind,task", [("hetsngp", "multiclass"), ("hetsngp", "multilabel"),
                                       ("sngp", "multiclass"), ("sngp", "multilabel")])
def test_same_seed_bit_identical_different_seeds_differ(kind, task):
    head = _head(kind)
    h = torch.randn(5, 32)
    a, b = _pred(head, h, task=task, seed=4), _pred(head, h, task=task, seed=4)
    for f in FIELDS:
        assert torch.equal(getattr(a, f), getattr(b, f)), f
    c = _pred(head, h, task=task, seed=5)
    if task == "multiclass":
        assert not torch.equal(a.probs, c.probs)
    if task == "multilabel":  # deterministic quadrature: the seed is unused
        assert torch.equal(a.probs, c.probs)
    else:
        assert not torch.equal(a.aleatoric, c.aleatoric)
    # a torch.Generator works too, and the global RNG is neither used nor advanced
    state = torch.get_rng_state()
    g = _pred(head, h, task=task, seed=torch.Generator().manual_seed(4))
    assert torch.equal(torch.get_rng_state(), state)
    assert torch.isfinite(g.probs).all()
    # the evaluation-mode forward is predict(seed=eval_seed)
    with torch.no_grad():
        out = head(h, task=task)
    d = _pred(head, h, task=task, seed=head.eval_seed)
    assert torch.equal(out.probs, d.probs) and torch.equal(out.aleatoric, d.aleatoric)


def _rel_diff(a, b, fields=FIELDS) -> float:
    """max over fields of |a - b| / max(1, |a|) (for the mutual information: / max(1, total),
    as it is a difference of two entropies of that size)."""
    worst = 0.0
    for f in fields:
        x, y = getattr(a, f), getattr(b, f)
        scale = (a.total if f == "mutual_information" else x).abs().clamp_min(1.0)
        worst = max(worst, float(((x - y).abs() / scale).max()))
    return worst


@pytest.mark.parametrize("kind,task", [("hetsngp", "multiclass"), ("hetsngp", "multilabel"),
                                       ("sngp", "multiclass"), ("sngp", "multilabel")])
def test_batch_invariance(kind, task):
    """Each sample's prediction alone (batch 1), in batches of 7, in one batch of 64 and with its
    neighbours shuffled agree to float32 rounding: the noise is shared, only the GEMMs of the
    linear layers / GP variance round differently per batch shape. Measured (K = 415, S = 1000):
    probs <= 7e-7 absolute (multiclass <= 3e-8); entropies and MI <= 1.5e-6 absolute on values
    of ~6 nats; all fields <= 1e-6 relative, which is asserted, except the multilabel logits
    ``logit(q_bar)`` (<= 2.4e-6: d logit = dq / (q (1 - q)) amplifies the probability rounding)."""
    head = _head(kind)
    h = torch.randn(64, 32)
    full = _pred(head, h, task=task, seed=1)

    def cat(preds):
        return type(full)(**{f: torch.cat([getattr(p, f) for p in preds]) for f in FIELDS},
                          mean_logits=full.mean_logits, epistemic=full.epistemic)

    ones = cat([_pred(head, h[i:i + 1], task=task, seed=1) for i in range(64)])
    sevens = cat([_pred(head, h[i:i + 7], task=task, seed=1) for i in range(0, 64, 7)])
    perm = torch.randperm(64, generator=torch.Generator().manual_seed(0))
    shuffled = _pred(head, h[perm], task=task, seed=1)
    unperm = type(full)(**{f: getattr(shuffled, f)[torch.argsort(perm)] for f in FIELDS},
                        mean_logits=full.mean_logits, epistemic=full.epistemic)
    fields = [f for f in FIELDS if not (task == "multilabel" and f == "logits")]
    for other in (ones, sevens, unperm):
        assert float((other.probs - full.probs).abs().max()) <= 1e-6
        assert _rel_diff(full, other, fields) <= 1e-6, _rel_diff(full, other, fields)
        assert _rel_diff(full, other, ["logits"]) <= 4e-6


def test_thread_count_does_not_matter():
    head = _head()
    h = torch.randn(16, 32)
    n = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = _pred(head, h, seed=0)
        torch.set_num_threads(2)
        two = _pred(head, h, seed=0)
    finally:
        torch.set_num_threads(n)
    assert float((one.probs - two.probs).abs().max()) <= 1e-6
    assert _rel_diff(one, two) <= 1e-6


def test_noise_is_device_and_dtype_independent():
    a = mc_noise(7, 50, 9, 3, dtype=torch.float64)
    b = mc_noise(7, 50, 9, 3, dtype=torch.float32)
    np.testing.assert_allclose(_np(b.gp), _np(a.gp), rtol=1e-7)
    gen = torch.Generator().manual_seed(7)
    assert torch.equal(a.gp, torch.randn(50, 9, generator=gen, dtype=torch.float64))
    assert torch.equal(a.diag, torch.randn(50, 9, generator=gen, dtype=torch.float64))
    assert torch.equal(a.factor, torch.randn(50, 3, generator=gen, dtype=torch.float64))


def test_fast_probs_error_no_larger_than_paper_estimator():
    """RMS error of p_bar against a 200000-sample reference: the fast estimator (1000 joint draws
    split into GP + het parts) vs the paper's plain 1000-sample estimator, over 24 seeds. Both are
    averages of 1000 iid draws of the same distribution, so the errors agree up to MC noise of
    the RMS itself (~10% here)."""
    K = 20
    head = _head(K=K, m=8, dtype=torch.float64, num_factors=3, sngp_var_weight=0.5)
    with torch.no_grad():
        head.gp.beta.weight.normal_(0, 1.5)
        head.diag.bias.fill_(0.5)
    h = torch.randn(8, 8, dtype=torch.float64)
    with torch.no_grad():
        q = head.predictive_inputs(h)
        args = (q["mu"], q["gp_scale"], q["v"], q["diag_scale"])
        ref, *_ = het_softmax_plain(*args, mc_noise(12345, 200_000, K, 3, dtype=torch.float64), 2, probs_only=True)
        fast, paper = [], []
        for seed in range(24):
            fast.append(_pred(head, h, seed=seed).probs - ref)
            paper.append(_pred(head, h, seed=seed, estimator="plain", gp_samples=2).probs - ref)
    rms_fast = float(torch.stack(fast).square().mean().sqrt())
    rms_paper = float(torch.stack(paper).square().mean().sqrt())
    assert rms_fast <= 1.1 * rms_paper, (rms_fast, rms_paper)
    assert rms_fast < 0.01
    # multilabel: deterministic quadrature vs 1000 MC samples, against the same kind of reference
    with torch.no_grad():
        from model.heads.predictive import het_sigmoid_plain

        ref_ml = het_sigmoid_plain(*args, mc_noise(54321, 200_000, K, 3, dtype=torch.float64), 2)[0]
        quad = _pred(head, h, task="multilabel").probs
        mc = [_pred(head, h, task="multilabel", seed=s, estimator="plain", gp_samples=2).probs for s in range(8)]
    err_quad = float((quad - ref_ml).square().mean().sqrt())
    err_mc = float((torch.stack(mc) - ref_ml).square().mean().sqrt())
    assert err_quad <= err_mc, (err_quad, err_mc)
    assert err_quad < 0.2 * err_mc  # the quadrature error is mostly the reference's own MC error
