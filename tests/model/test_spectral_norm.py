"""Soft spectral bound: exact norms (explicit operator matrices, float64) stay <= c."""

import numpy as np
import pytest
import torch
from torch import nn

from model.network import AnchorClassifier
from model.spectral_norm import (
    LipschitzBatchNorm2d,
    SpectralNormConfig,
    apply_spectral_norm,
    bounded_layers,
    spectral_norm_estimate,
)


def conv_operator_matrix(conv: nn.Conv2d, shape) -> np.ndarray:
    """The conv layer (no bias) as an explicit matrix on inputs of ``shape`` [C, H, W], float64."""
    n = int(np.prod(shape))
    basis = torch.eye(n, dtype=torch.float64).reshape(n, *shape)
    out = torch.nn.functional.conv2d(basis, conv.weight.detach().double(), None, conv.stride, conv.padding)
    return out.reshape(n, -1).T.numpy()


def exact_norm(layer: nn.Module, mode: str) -> float:
    if isinstance(layer, nn.Linear) or mode == "kernel":
        w = layer.weight.detach().double().reshape(layer.weight.shape[0], -1).numpy()
        return float(np.linalg.norm(w, 2))
    return float(np.linalg.norm(conv_operator_matrix(layer, layer._sn_input_shape), 2))


@pytest.mark.parametrize(("conv_norm", "n_iter", "tol"), [("operator", 1, 1.10), ("operator", 4, 1.03), ("kernel", 1, 1.02)])
def test_every_layer_bounded_after_optimiser_steps(conv_norm, n_iter, tol):
    """Exact norms after 8 SGD steps: <= c up to the documented power-iteration lag."""
    torch.manual_seed(0)
    c = 1.5
    net = AnchorClassifier("resnet-micro", hidden_dim=16, head="softmax", num_classes=5,
                           sn_config=SpectralNormConfig(bound=c, conv_norm=conv_norm, n_power_iterations=n_iter))
    x, s, y = torch.rand(8, 3, 16, 16), torch.randn(8, 3), torch.randint(0, 5, (8,))
    opt = torch.optim.SGD(net.parameters(), lr=0.05, momentum=0.9)
    net.attach_optimizer(opt)
    for _ in range(8):
        loss = torch.nn.functional.cross_entropy(net(x, s).logits, y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    layers = list(bounded_layers(net.feature_extractor))
    assert len(layers) == net.feature_extractor.num_bounded == 13  # 12 convs (stem, 2 + 3 + 3 + 3 in the stages) + the hidden layer
    norms = {name: exact_norm(m, conv_norm) for name, m in layers}
    assert max(norms.values()) <= c * tol, norms
    assert exact_norm(net.feature_extractor.hidden, conv_norm) <= c * (1 + 1e-3)  # linear: tight
    assert max(norms.values()) >= c * 0.9  # the bound is active, not vacuous
    # the in-tree estimator agrees with the explicit matrix
    for name, m in layers[:2] + layers[-1:]:  # stem, a 3x3 conv, the hidden linear layer
        assert spectral_norm_estimate(m, n_iter=300) == pytest.approx(norms[name], rel=1e-3)


def test_operator_norm_differs_from_kernel_norm():
    """Why 'operator' is the default: the reshaped kernel norm is not the layer's Lipschitz constant."""
    torch.manual_seed(1)
    conv = nn.Conv2d(2, 3, 3, padding=1, bias=False)
    op = np.linalg.norm(conv_operator_matrix(conv, (2, 6, 6)), 2)
    ker = np.linalg.norm(conv.weight.detach().double().reshape(3, -1).numpy(), 2)
    assert ker < op <= 3 * ker + 1e-9  # sqrt(k_h k_w) = 3


def test_eval_forward_does_not_touch_weights_and_state_dict_is_plain():
    torch.manual_seed(2)
    net = AnchorClassifier("tiny", hidden_dim=8, head="softmax", num_classes=3, sn_bound=1.0)
    x, s = torch.rand(2, 3, 16, 16), torch.randn(2, 3)
    net(x, s)
    keys = set(net.state_dict())
    assert not any("sn_" in k for k in keys)
    net.eval()
    before = {k: v.clone() for k, v in net.state_dict().items()}
    net(x, s)
    after = net.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_batchnorm_clamp_bounds_lipschitz_constant():
    torch.manual_seed(3)
    model = nn.Sequential(nn.Conv2d(3, 4, 3, padding=1, bias=False), nn.BatchNorm2d(4))
    with torch.no_grad():
        model[1].weight.copy_(torch.tensor([5.0, 0.1, -7.0, 1.0]))
        model[1].running_var.fill_(0.5)
    apply_spectral_norm(model, SpectralNormConfig(bound=2.0, batchnorm="clamp"))
    bn = model[1]
    assert isinstance(bn, LipschitzBatchNorm2d)
    bn.eval()
    x = torch.randn(1, 4, 5, 5)
    y = bn(x) - bn(torch.zeros_like(x))
    # per-channel gain gamma_eff/sqrt(var+eps) has max exactly 2 after the clamp
    gains = (y / x).reshape(4, -1).mean(-1).abs()
    assert float(gains.max().detach()) == pytest.approx(2.0, rel=1e-4)
    assert float(bn.lipschitz().detach()) == pytest.approx(7.0 / np.sqrt(0.5 + 1e-5), rel=1e-6)  # gamma itself kept
    # plain mode (the reference's actual behaviour) leaves BN alone
    plain = nn.Sequential(nn.Conv2d(3, 4, 3, bias=False), nn.BatchNorm2d(4))
    apply_spectral_norm(plain, SpectralNormConfig(bound=2.0))
    assert type(plain[1]) is nn.BatchNorm2d


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match="bound"):
        SpectralNormConfig(bound=0)
    with pytest.raises(ValueError, match="batchnorm"):
        SpectralNormConfig(batchnorm="sn")
