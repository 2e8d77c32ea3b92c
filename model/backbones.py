"""Image backbones written here (torchvision does not import beside torch 2.13), in one registry.

API (timm-style):
    ``@register_backbone("name")`` registers a factory ``(**kw) -> Backbone``;
    ``build_backbone(name, **kw)`` builds one; ``list_backbones()`` lists the names.

Every backbone maps ``image [B, 3, H, W]`` (float, any H, W >= 32 for the ResNets) to the
global-average-pooled feature ``[B, out_dim]`` and exposes ``.out_dim``.

Registered:
    ``resnet50``      ResNet-50 v1.5 (bottleneck, stride in the 3x3 conv), 2048-d: the paper's.
    ``resnet18``      ResNet-18 (basic blocks), 512-d.
    ``resnet-micro``  basic-block ResNet, one block per stage, widths 8/16/32/64: a test variant
                      with the same code path (stem, shortcuts, BN) as the real ones.
    ``tiny``          two 3x3/2 convs + BN + ReLU, 16-d: the whole loop runs on CPU in seconds.

All convs are bias-free with He-normal (fan-in) init and BN after every conv, as in the
reference; no ImageNet weights (the reference trains from scratch in both stages, too).
Spectral normalisation is applied afterwards by :mod:`model.spectral_norm`.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import nn

__all__ = ["Backbone", "register_backbone", "build_backbone", "list_backbones", "BACKBONES"]


class Backbone(nn.Module):
    """Base class: ``forward(image [B,3,H,W]) -> [B, out_dim]`` (global-average pooled)."""

    out_dim: int


BACKBONES: dict[str, Callable[..., Backbone]] = {}


def register_backbone(name: str) -> Callable[[Callable[..., Backbone]], Callable[..., Backbone]]:
    """Decorator registering a backbone factory under ``name`` (duplicate names are an error)."""

    def deco(fn: Callable[..., Backbone]) -> Callable[..., Backbone]:
        if name in BACKBONES:
            raise ValueError(f"backbone {name!r} is already registered")
        BACKBONES[name] = fn
        return fn

    return deco


def build_backbone(name: str, **kwargs) -> Backbone:
    """Build the registered backbone ``name`` with factory keyword arguments ``kwargs``."""
    try:
        factory = BACKBONES[name]
    except KeyError:
        raise KeyError(f"unknown backbone {name!r}; registered: {', '.join(list_backbones())}") from None
    return factory(**kwargs)


def list_backbones() -> list[str]:
    return sorted(BACKBONES)


def _conv(cin: int, cout: int, k: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2, bias=False)


def _init_weights(module: nn.Module) -> None:
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_in", nonlinearity="relu")
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


def _shortcut(cin: int, cout: int, stride: int, bn_momentum: float) -> nn.Module:
    """Identity, or a 1x1 projection + BN whenever the block changes the shape (torchvision's
    ``downsample``)."""
    if stride == 1 and cin == cout:
        return nn.Identity()
    return nn.Sequential(_conv(cin, cout, 1, stride), nn.BatchNorm2d(cout, momentum=bn_momentum))


class BasicBlock(nn.Module):
    """3x3 -> 3x3 residual block (ResNet-18/34)."""

    expansion = 1

    def __init__(self, cin: int, width: int, stride: int, bn_momentum: float):
        super().__init__()
        cout = width * self.expansion
        self.conv1 = _conv(cin, width, 3, stride)
        self.bn1 = nn.BatchNorm2d(width, momentum=bn_momentum)
        self.conv2 = _conv(width, cout, 3)
        self.bn2 = nn.BatchNorm2d(cout, momentum=bn_momentum)
        self.relu = nn.ReLU(inplace=True)
        self.shortcut = _shortcut(cin, cout, stride, bn_momentum)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + self.shortcut(x))


class Bottleneck(nn.Module):
    """1x1 -> 3x3 (stride here: v1.5) -> 1x1 x4 residual block (ResNet-50)."""

    expansion = 4

    def __init__(self, cin: int, width: int, stride: int, bn_momentum: float):
        super().__init__()
        cout = width * self.expansion
        self.conv1 = _conv(cin, width, 1)
        self.bn1 = nn.BatchNorm2d(width, momentum=bn_momentum)
        self.conv2 = _conv(width, width, 3, stride)
        self.bn2 = nn.BatchNorm2d(width, momentum=bn_momentum)
        self.conv3 = _conv(width, cout, 1)
        self.bn3 = nn.BatchNorm2d(cout, momentum=bn_momentum)
        self.relu = nn.ReLU(inplace=True)
        self.shortcut = _shortcut(cin, cout, stride, bn_momentum)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.relu(self.bn2(self.conv2(out)))
        out = self.bn3(self.conv3(out))
        return self.relu(out + self.shortcut(x))


class ResNet(Backbone):
    """Generic ResNet: 7x7/2 stem (64 ch by default), BN, ReLU, 3x3/2 max-pool, 4 stages, GAP.

    Args:
        block: ``BasicBlock`` or ``Bottleneck``.
        layers: blocks per stage, e.g. (3, 4, 6, 3).
        widths: block widths per stage, e.g. (64, 128, 256, 512).
        stem_width: channels of the stem conv.
        bn_momentum: PyTorch BN momentum (0.1 == Keras 0.9, as in the reference).
    """

    def __init__(
        self,
        block: type[BasicBlock] | type[Bottleneck],
        layers: Sequence[int],
        widths: Sequence[int] = (64, 128, 256, 512),
        stem_width: int = 64,
        bn_momentum: float = 0.1,
    ):
        super().__init__()
        self.stem = nn.Sequential(
            nn.Conv2d(3, stem_width, 7, stride=2, padding=3, bias=False),
            nn.BatchNorm2d(stem_width, momentum=bn_momentum),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, stride=2, padding=1),
        )
        stages = []
        cin = stem_width
        for i, (n, w) in enumerate(zip(layers, widths, strict=True)):
            blocks = []
            for j in range(n):
                stride = 2 if (i > 0 and j == 0) else 1
                blocks.append(block(cin, w, stride, bn_momentum))
                cin = w * block.expansion
            stages.append(nn.Sequential(*blocks))
        self.stages = nn.Sequential(*stages)
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.out_dim = cin
        _init_weights(self)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.pool(self.stages(self.stem(image))).flatten(1)


class TinyConvNet(Backbone):
    """Two 3x3/2 conv + BN + ReLU layers and GAP; for tests and CPU smoke runs."""

    def __init__(self, width: int = 8, bn_momentum: float = 0.1):
        super().__init__()
        self.features = nn.Sequential(
            _conv(3, width, 3, 2),
            nn.BatchNorm2d(width, momentum=bn_momentum),
            nn.ReLU(inplace=True),
            _conv(width, 2 * width, 3, 2),
            nn.BatchNorm2d(2 * width, momentum=bn_momentum),
            nn.ReLU(inplace=True),
        )
        self.pool = nn.AdaptiveAvgPool2d(1)
        self.out_dim = 2 * width
        _init_weights(self)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.pool(self.features(image)).flatten(1)


@register_backbone("resnet50")
def resnet50(bn_momentum: float = 0.1) -> ResNet:
    return ResNet(Bottleneck, (3, 4, 6, 3), bn_momentum=bn_momentum)


@register_backbone("resnet18")
def resnet18(bn_momentum: float = 0.1) -> ResNet:
    return ResNet(BasicBlock, (2, 2, 2, 2), bn_momentum=bn_momentum)


@register_backbone("resnet-micro")
def resnet_micro(bn_momentum: float = 0.1) -> ResNet:
    return ResNet(BasicBlock, (1, 1, 1, 1), widths=(8, 16, 32, 64), stem_width=8, bn_momentum=bn_momentum)


@register_backbone("tiny")
def tiny(width: int = 8, bn_momentum: float = 0.1) -> TinyConvNet:
    return TinyConvNet(width=width, bn_momentum=bn_momentum)
