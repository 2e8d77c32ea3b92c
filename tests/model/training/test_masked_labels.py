"""Missing rule labels are missing: stage 1 masks them out of its loss and its validation BCE,
and a rule without any label is refused instead of being trained as all-compliant."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from torch import nn
from typer.testing import CliRunner

from model.api import ModelOutput
from model.cli import app
from model.config import load_config
from model.data import ArtifactDataset, ArtifactError
from model.losses import rule_bce
from model.runtime import DistInfo
from model.train import Context, eval_loader, evaluate_task, run_stage1
from model.training.tasks import StageTask
from tests.fixtures.tiny_artifacts import write_tiny_artifacts

from .helpers import TINY

RULES = ["drivable_area", "red_light"]
DROPPED = [(0, "red_light"), (1, "red_light"), (2, "drivable_area"), (30, "red_light"), (31, "drivable_area")]


@pytest.fixture(scope="module")
def gappy(tmp_path_factory):
    """48 samples (train 0..29, val 30..38, test 39..47) with some label rows removed."""
    return write_tiny_artifacts(tmp_path_factory.mktemp("gappy") / "ds", drop_labels=DROPPED)


def _labels_from_parquet(root, idx: int):
    """{rule: [K] bool} of sample idx straight from the label tables (None where missing)."""
    split = "mini_val" if idx >= 39 else "mini_train"
    out = {}
    for rule in RULES:
        t = pq.read_table(root / "labels" / f"split={split}" / f"rule={rule}").to_pydict()
        out[rule] = np.array(t["compliant"][t["sample_idx"].index(idx)]) if idx in t["sample_idx"] else None
    return out


def _hand_bce(root, sample_idx, logits) -> tuple[float, int]:
    """sum over labelled samples of sum_k BCE(AND label, sigmoid(z)), and their count."""
    total, n = 0.0, 0
    for i, z in zip(sample_idx.tolist(), logits.double(), strict=True):
        lab = _labels_from_parquet(root, i)
        if any(v is None for v in lab.values()):
            continue
        y = torch.from_numpy(np.logical_and.reduce(list(lab.values()))).double()
        p = torch.sigmoid(z)
        total += float(-(y * torch.log(p) + (1 - y) * torch.log(1 - p)).sum())
        n += 1
    return total, n


def test_stage1_loss_equals_the_hand_computed_masked_loss(gappy):
    ds = ArtifactDataset(gappy, role="train", rules=RULES)
    assert ds.labelled.shape == (len(ds), 2)
    assert ds.label_coverage() == pytest.approx({"drivable_area": 29 / 30, "red_light": 28 / 30})
    rows = list(range(8))  # sample_idx 0..7: 0, 1 lack red_light, 2 lacks drivable_area
    batch = ds.__getitems__(rows)
    assert batch.rule_mask[:3].all(1).tolist() == [False, False, False] and batch.rule_mask[3:].all()
    logits = torch.randn(8, ds.num_classes, generator=torch.Generator().manual_seed(0))
    out = ModelOutput(logits, torch.sigmoid(logits), torch.zeros(8), torch.zeros(8))
    task = StageTask("t", "multilabel", RULES, monitor="rule_bce")

    total, n = _hand_bce(gappy, batch.sample_idx, logits)
    assert n == 5
    got = task.data_loss(out, batch)
    assert float(got) == pytest.approx(total / n, rel=1e-6)
    assert float(task.data_loss(out, batch, reduction="sum")) == pytest.approx(total, rel=1e-6)
    # the old behaviour (missing = all-compliant) is measurably different
    assert float(rule_bce(out, task.target(batch))) != pytest.approx(total / n, rel=1e-3)
    # gradients: the unlabelled samples get none
    z = logits.clone().requires_grad_(True)
    task.data_loss(ModelOutput(z, torch.sigmoid(z), torch.zeros(8), torch.zeros(8)), batch).backward()
    assert (z.grad[:3] == 0).all() and (z.grad[3:] != 0).any()
    # a batch with no labelled sample contributes nothing (not NaN)
    none = ds.__getitems__([0, 1, 2])
    lo3 = ModelOutput(logits[:3], torch.sigmoid(logits[:3]), torch.zeros(3), torch.zeros(3))
    assert float(task.data_loss(lo3, none)) == 0.0


class _FixedLogits(nn.Module):
    """A 'model' whose multilabel logits are a fixed function of the sample index."""

    def __init__(self, k: int):
        super().__init__()
        self.table = torch.randn(64, k, generator=torch.Generator().manual_seed(1))

    def forward(self, batch, task="multilabel"):
        z = self.table[batch.sample_idx]
        zeros = torch.zeros(len(z))
        return ModelOutput(z, torch.sigmoid(z), zeros, zeros)


def test_validation_bce_is_masked_too(gappy):
    cfg = load_config("cpu-small", [*TINY, f"data.artifacts={gappy}", "data.eval_batch_size=4"])
    ctx = Context(cfg, torch.device("cpu"), DistInfo(), None, False)
    ds = ArtifactDataset(gappy, role="val", rules=RULES)
    model = _FixedLogits(ds.num_classes)
    task = StageTask("t", "multilabel", RULES, monitor="rule_bce")
    val = evaluate_task(ctx, model, task, eval_loader(ctx, ds), ds.anchors)
    total, n = _hand_bce(gappy, torch.from_numpy(ds.sample_idx), model.table[torch.from_numpy(ds.sample_idx)])
    assert n == len(ds) - 2 and val["n_labelled"] == n
    assert val["rule_bce"] == pytest.approx(total / n, rel=1e-6)


def test_a_rule_without_any_label_is_refused(tmp_path):
    train = range(0, 30)
    root = write_tiny_artifacts(tmp_path / "ds", drop_labels=[(i, "red_light") for i in train])
    with pytest.raises(ArtifactError) as e:
        ArtifactDataset(root, role="train", rules="unified")
    msg = str(e.value)
    assert "['red_light']" in msg and "no label for any of the 30 'train' samples" in msg
    assert "shift-label build" in msg and "stage1.rule_sets" in msg and "\n" not in msg
    ArtifactDataset(root, role="train", rules="drivability")  # other rules stay usable
    sets = [x for s in TINY for x in ("--set", s)]
    res = CliRunner().invoke(app, ["stage1", "-a", str(root), "-o", str(tmp_path / "s1"), *sets])
    assert res.exit_code == 2, res.output
    out = res.output.strip()
    assert out.startswith("error:") and "red_light" in out and len(out.splitlines()) == 1, out


def test_stage1_trains_on_the_labelled_samples_and_says_so(gappy, tmp_path, capsys):
    cfg = load_config("cpu-small", [*TINY, f"data.artifacts={gappy}", "model.name=sngp-rules",
                                    "stage1.rule_sets=drivability,stop"])
    run_stage1(cfg, tmp_path / "s1")
    err = capsys.readouterr().err
    assert "masked out of the stage-1 loss" in err and "not treated as compliant" in err
    hist = json.loads((tmp_path / "s1" / "task0-unified-drivability+stop" / "metrics.json").read_text())["epochs"]
    n_val = 9 - 2  # val samples 30 and 31 lack a rule of the unified task
    assert hist[0]["val_n_labelled"] == n_val and np.isfinite(hist[0]["val_rule_bce"])
