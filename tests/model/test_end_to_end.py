"""Every head trains end to end on the tiny artifact set on CPU; seeded runs are bit-identical."""

import pytest
import torch

from model.data import ArtifactDataset, make_loader
from model.losses import anchor_nll, rule_bce
from model.network import AnchorClassifier

HEAD_KWARGS = {
    "softmax": {},
    "sngp": {"num_features": 128},
    "hetsngp": {"num_features": 128, "num_factors": 3, "train_mc_samples": 16, "test_mc_samples": 64},
}


def _run(root, head, task, seed=0, epochs=12):
    torch.manual_seed(seed)
    ds = ArtifactDataset(root, role="train", rules="unified" if task == "multilabel" else None)
    model = AnchorClassifier("tiny", hidden_dim=32, head=head, num_classes=ds.num_classes, sn_bound=3.0,
                             head_kwargs=HEAD_KWARGS[head])
    opt = torch.optim.Adam(model.parameters(), lr=2e-2)
    model.attach_optimizer(opt)
    losses = []
    for epoch in range(epochs):
        model.train()
        model.reset_precision()
        total = 0.0
        for batch in make_loader(ds, batch_size=10, shuffle=True, seed=seed + epoch):
            out = model(batch, task=task)
            loss = anchor_nll(out, batch.gt_class) if task == "multiclass" else rule_bce(out, batch.rule_labels, batch.rule_mask)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(batch)
        losses.append(total / len(ds))
    model.eval()
    with torch.no_grad():
        out = model(next(iter(make_loader(ds, batch_size=len(ds)))), task=task)
    return losses, out, model


@pytest.mark.parametrize("task", ["multiclass", "multilabel"])
@pytest.mark.parametrize("head", ["softmax", "sngp", "hetsngp"])
def test_head_trains_and_loss_decreases(tiny_artifacts, head, task):
    losses, out, model = _run(tiny_artifacts, head, task)
    assert losses[-1] < 0.7 * losses[0], losses
    assert torch.isfinite(out.probs).all() and torch.isfinite(out.epistemic).all()
    if task == "multiclass":
        assert torch.allclose(out.probs.sum(-1), torch.ones(len(out.probs)), atol=1e-5)
    if head != "softmax":
        assert (out.epistemic > 0).all()  # GP variance from the accumulated precision
        assert int(model.head.gp.n_accumulated) == 30  # one epoch's worth: reset every epoch


def test_seeded_runs_are_bit_identical(tiny_artifacts):
    a_losses, a_out, a_model = _run(tiny_artifacts, "hetsngp", "multiclass", seed=3, epochs=2)
    b_losses, b_out, b_model = _run(tiny_artifacts, "hetsngp", "multiclass", seed=3, epochs=2)
    assert a_losses == b_losses
    assert torch.equal(a_out.probs, b_out.probs)
    sa, sb = a_model.state_dict(), b_model.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    c_losses, _, _ = _run(tiny_artifacts, "hetsngp", "multiclass", seed=4, epochs=2)
    assert c_losses != a_losses
