"""Config -> objects, through the registries: what a run trains is built here and nowhere else.

* :func:`build_model`: the ``model.network.AnchorClassifier`` of ``cfg.model``: the backbone from
  ``model.backbones`` by name, the head from ``model.heads.HEADS`` by the model's head
  (``model.config.MODELS``), its constructor arguments from the ``model.*`` keys the head
  declares (``Head.config_kwargs``). No head is named here: a registered head is built like the
  built-in ones.
* :func:`set_temperature`: a stage's softmax temperature on the head (not in the state dict).
* :func:`build_optimizer`: a stage's SGD with the spectral-bound projection after every step.
* :func:`build_penalty`: a stage's ``model.priors.PriorPenalty`` (lambda_GP, lambda_NN over N).
* :func:`prior_mismatch`: whether a prior fits the model: the keys the trunk and the heads mark
  ``binds_prior`` (``model.config.ConfigKey``) must be the prior's.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from model.config import Config, ModelConfig, StageConfig, model_keys

__all__ = ["build_model", "build_optimizer", "build_penalty", "head_kwargs", "prior_mismatch", "set_temperature"]


def head_kwargs(m: ModelConfig) -> dict[str, Any]:
    """The constructor arguments of the model's head, from the ``model.*`` keys it declares."""
    from model.heads import HEADS

    try:
        cls = HEADS[m.head]
    except KeyError:
        raise KeyError(f"model {m.name!r} uses head {m.head!r}, which is not registered; registered: "
                       f"{', '.join(sorted(HEADS))}") from None
    return cls.config_kwargs(m)


def build_model(cfg: Config, num_anchors: int, state_dim: int = 3) -> nn.Module:
    """The `AnchorClassifier` of `cfg.model` for K = num_anchors."""
    from model.network import AnchorClassifier

    m = cfg.model
    return AnchorClassifier(m.backbone, hidden_dim=m.hidden_dim, head=m.head,
                            num_classes=num_anchors, sn_bound=m.spec_norm_bound,
                            state_dim=state_dim, head_kwargs=head_kwargs(m), state_norm=m.state_norm)


def set_temperature(model: nn.Module, temperature: float) -> None:
    """τ of the (het)SNGP head; not part of the state dict, so set it whenever a model is built."""
    from model.training.context import head_of

    head = head_of(model)
    if hasattr(head, "temperature"):
        head.temperature = temperature


def build_optimizer(model: nn.Module, stage: StageConfig) -> torch.optim.Optimizer:
    """SGD(``stage.lr``, ``stage.momentum``) over the model's parameters; the spectral bound is
    projected after every step (``AnchorClassifier.attach_optimizer``)."""
    from model.training.context import unwrap

    opt = torch.optim.SGD(unwrap(model).parameters(), lr=stage.lr, momentum=stage.momentum)
    unwrap(model).attach_optimizer(opt)
    return opt


def build_penalty(prior, stage: StageConfig, n_train: int):
    """The prior penalty of a stage regularised by ``prior`` (``stage.lambda_gp``,
    ``stage.lambda_nn``; N = ``n_train``, the training-set size)."""
    from model.priors import PriorPenalty

    return PriorPenalty(prior, n_train=n_train, lambda_gp=stage.lambda_gp, lambda_nn=stage.lambda_nn)


def prior_mismatch(prior, cfg: Config) -> str:
    """'' if the prior's architecture matches cfg.model, else the first differing key (of those
    declared ``binds_prior``, in config.json's key order)."""
    want = cfg.to_dict()["model"]
    for key, spec in model_keys().items():
        if spec.binds_prior and key in prior.config and prior.config[key] != want[key]:
            return f"model.{key}: prior {prior.config[key]!r}, now {want[key]!r}"
    return ""
