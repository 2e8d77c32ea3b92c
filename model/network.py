"""The CoverNet trunk with a pluggable head (paper Sec. III-A/B).

    image [B,3,H,W] --backbone--> GAP [B,C] --concat state [B,3]--> [B,C+3]
        --SN Linear(hidden_dim, no bias) + ReLU--> h [B,hidden_dim] --head--> ModelOutput

``h`` is the feature ``f_theta_NN(x)`` of the paper; the feature extractor ``theta_NN`` is the
backbone plus the hidden layer (``model.feature_extractor``), and every conv and linear layer in
it carries the soft spectral bound (``model.spectral_norm``) unless ``sn_bound=None``. The head
(``model.heads``) is not spectrally bounded (its RFF weights are fixed).

    from model.network import AnchorClassifier
    net = AnchorClassifier("resnet50", hidden_dim=4096, head="hetsngp", num_classes=415,
                           sn_bound=2.65, head_kwargs={"num_factors": 10, "temperature": 1.25})
    out = net(batch, task="multiclass")         # or net(image, state, task=...)
    h = net.features(batch)                     # [B, hidden_dim]
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from model.api import Batch, ModelOutput
from model.backbones import build_backbone
from model.heads import Head, Task, build_head
from model.spectral_norm import SpectralNormConfig, apply_spectral_norm, register_projection_hook

__all__ = ["FeatureExtractor", "AnchorClassifier"]


def _split_inputs(x: Batch | torch.Tensor, state: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    if isinstance(x, Batch):
        if state is not None:
            raise TypeError("pass either a Batch or (image, state), not both")
        return x.image, x.state
    if state is None:
        raise TypeError("forward(image, state): state [B, 3] is required with an image tensor")
    return x, state


class FeatureExtractor(nn.Module):
    """``h = ReLU(W [GAP(backbone(image)) ; state])``, W spectrally bounded, no bias."""

    def __init__(
        self,
        backbone_name: str,
        hidden_dim: int,
        state_dim: int = 3,
        backbone_kwargs: dict[str, Any] | None = None,
        spectral_norm: SpectralNormConfig | None = None,
        state_norm: bool = False,
    ):
        super().__init__()
        self.backbone = build_backbone(backbone_name, **(backbone_kwargs or {}))
        # Raw state (m/s, m/s^2, rad/s) spans 0..15 against O(1) pooled image features: fast
        # agents then drive most hidden ReLUs negative (dead features, near-uniform predictions).
        # state_norm standardises it with batch statistics (running stats at eval; no affine
        # parameters, so no extra weights for the prior to bind).
        self.state_norm: nn.Module = nn.BatchNorm1d(state_dim, affine=False) if state_norm else nn.Identity()
        self.hidden = nn.Linear(self.backbone.out_dim + state_dim, hidden_dim, bias=False)
        self.act = nn.ReLU()
        self.out_dim = hidden_dim
        self.spectral_norm = spectral_norm
        self.num_bounded = apply_spectral_norm(self, spectral_norm) if spectral_norm is not None else 0

    def forward(self, image: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        pooled = self.backbone(image)
        state = self.state_norm(state.to(pooled.dtype))
        return self.act(self.hidden(torch.cat([pooled, state], dim=1)))


class AnchorClassifier(nn.Module):
    """CoverNet-style anchor classifier.

    Args:
        backbone_name: a registered backbone (``model.backbones.list_backbones()``).
        hidden_dim: size of h (4096 in the paper preset).
        head: a registered head (``"softmax"``, ``"sngp"``, ``"hetsngp"``).
        num_classes: K, the number of anchors.
        sn_bound: spectral bound c on the feature extractor (paper 2.65); ``None`` disables it.
        state_dim: agent state size (velocity, acceleration, yaw rate).
        head_kwargs / backbone_kwargs: forwarded to the factories.
        sn_config: full :class:`SpectralNormConfig` (overrides ``sn_bound`` when given).
    """

    def __init__(
        self,
        backbone_name: str = "resnet50",
        hidden_dim: int = 4096,
        head: str = "hetsngp",
        num_classes: int = 415,
        sn_bound: float | None = 2.65,
        state_dim: int = 3,
        head_kwargs: dict[str, Any] | None = None,
        backbone_kwargs: dict[str, Any] | None = None,
        sn_config: SpectralNormConfig | None = None,
        state_norm: bool = False,
    ):
        super().__init__()
        if sn_config is None and sn_bound is not None:
            sn_config = SpectralNormConfig(bound=sn_bound)
        self.config: dict[str, Any] = {
            "backbone_name": backbone_name, "hidden_dim": hidden_dim, "head": head,
            "num_classes": num_classes, "state_dim": state_dim,
            "head_kwargs": dict(head_kwargs or {}), "backbone_kwargs": dict(backbone_kwargs or {}),
            "spectral_norm": None if sn_config is None else dict(sn_config.__dict__),
            "state_norm": state_norm,
        }
        self.feature_extractor = FeatureExtractor(backbone_name, hidden_dim, state_dim, backbone_kwargs, sn_config,
                                                  state_norm=state_norm)
        self.head: Head = build_head(head, in_dim=hidden_dim, num_classes=num_classes, **(head_kwargs or {}))
        self.num_classes = num_classes

    def features(self, x: Batch | torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        """``h [B, hidden_dim]`` for a Batch or ``(image [B,3,H,W], state [B,3])``."""
        image, state = _split_inputs(x, state)
        return self.feature_extractor(image, state)

    def forward(self, x: Batch | torch.Tensor, state: torch.Tensor | None = None, task: Task = "multiclass") -> ModelOutput:
        return self.head(self.features(x, state), task=task)

    def reset_precision(self) -> None:
        """Reset the head's Laplace precision (start of every epoch); no-op for softmax."""
        self.head.reset_precision()

    @torch.no_grad()
    def update_precision(self, x: Batch | torch.Tensor, state: torch.Tensor | None = None, task: Task = "multiclass") -> None:
        """Add a batch to the precision explicitly (e.g. one final pass with a frozen network,
        with ``head.gp.auto_update_precision = False`` during training)."""
        self.head.update_precision(self.features(x, state), None, task)

    def attach_optimizer(self, optimizer: torch.optim.Optimizer):
        """Keep the spectral bound exact after every optimiser step (returns the hook handle)."""
        return register_projection_hook(optimizer, self.feature_extractor)
