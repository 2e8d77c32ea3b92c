"""Backbone registry, ResNet shapes and sizes, the trunk's two call forms."""

import re
from pathlib import Path

import pytest
import torch

from model.api import Batch
from model.backbones import BACKBONES, build_backbone, list_backbones, register_backbone
from model.data import ARTIFACT_SCHEMA_VERSION
from model.network import AnchorClassifier


def test_registry():
    assert {"resnet50", "resnet18", "resnet-micro", "tiny"} <= set(list_backbones())
    with pytest.raises(KeyError, match="registered: "):
        build_backbone("vit")
    with pytest.raises(ValueError, match="already registered"):
        register_backbone("tiny")(lambda: None)
    assert "tiny" in BACKBONES


@pytest.mark.parametrize(("name", "out_dim", "n_params"), [
    ("resnet50", 2048, 23_508_032),  # torchvision's resnet50 without fc
    ("resnet18", 512, 11_176_512),   # torchvision's resnet18 without fc
    ("resnet-micro", 64, None),
    ("tiny", 16, None),
])
def test_resnets_pool_to_out_dim(name, out_dim, n_params):
    torch.manual_seed(0)
    net = build_backbone(name).eval()
    assert net.out_dim == out_dim
    if n_params is not None:
        assert sum(p.numel() for p in net.parameters()) == n_params
    with torch.no_grad():
        y = net(torch.rand(2, 3, 64, 48))
    assert y.shape == (2, out_dim)


def test_bottleneck_is_v1_5():
    """The stride sits in the 3x3 conv of the first bottleneck of stages 2-4."""
    net = build_backbone("resnet50")
    first = net.stages[1][0]
    assert first.conv1.stride == (1, 1) and first.conv2.stride == (2, 2)


def test_trunk_accepts_batch_or_tensors_and_softmax_logits_are_unclipped():
    torch.manual_seed(0)
    net = AnchorClassifier("tiny", hidden_dim=12, head="softmax", num_classes=5, sn_bound=None).eval()
    image, state = torch.rand(3, 3, 16, 16), torch.randn(3, 3)
    batch = Batch(image, state, torch.zeros(3, 12, 2), torch.zeros(3, dtype=torch.long),
                  torch.ones(3, 0, 5, dtype=torch.bool), torch.arange(3), torch.ones(3, dtype=torch.bool))
    with torch.no_grad():
        a, b = net(batch), net(image, state)
        h = net.features(batch)
    assert torch.equal(a.logits, b.logits) and h.shape == (3, 12)
    assert (a.logits < 0).any()  # no ReLU on the logits (CoverNet baseline)
    with pytest.raises(TypeError):
        net(image)
    moved = batch.to("cpu")
    assert moved.rule_mask is None and torch.equal(moved.image, image)


def test_schema_version_matches_the_contract_document():
    doc = (Path(__file__).resolve().parents[2] / "ARTIFACTS.md").read_text()
    m = re.search(r"schema version (\d+)", doc)
    assert m and int(m.group(1)) == ARTIFACT_SCHEMA_VERSION


def test_state_norm_standardises_the_state_before_the_trunk():
    """With state_norm the trunk sees the state standardised by batch statistics (train mode),
    so rescaling the physical units of the state leaves the features unchanged."""
    from model.network import FeatureExtractor

    torch.manual_seed(0)
    fe = FeatureExtractor("resnet-micro", 16, state_dim=3, state_norm=True).train()
    img, state = torch.rand(8, 3, 32, 32), torch.randn(8, 3) * torch.tensor([5.0, 1.0, 0.1])
    torch.testing.assert_close(fe(img, state), fe(img, 10.0 * state + 3.0), rtol=1e-4, atol=1e-4)
    plain = FeatureExtractor("resnet-micro", 16, state_dim=3).train()
    assert isinstance(plain.state_norm, torch.nn.Identity)
