"""The one interface every output head implements, and the head registry.

A head maps the trunk feature ``h [B, m]`` to a :class:`model.api.ModelOutput` for one of two
tasks:

* ``task="multiclass"``: one categorical distribution over the K anchors (stage 2; the loss is
  ``model.losses.anchor_nll``); ``softmax(logits) == probs``.
* ``task="multilabel"``: K independent Bernoulli probabilities "anchor k complies with the
  rule(s)" (stage 1; the loss is ``model.losses.rule_bce``); ``sigmoid(logits) == probs``.

Evaluation: ``head.predict(h, *, task, num_samples=None, seed=None) -> Prediction``
(``model/heads/predictive.py``): the typed prediction with the entropy decomposition
(``total``, ``aleatoric``, ``mutual_information``) and the GP variance, seeded and independent of
the batch; the evaluation-mode ``forward`` is ``predict(...).to_model_output()`` with the head's
``eval_seed``. The training-mode forward is unchanged.

GP heads keep a Laplace precision matrix. ``reset_precision()`` (call at the start of every
epoch) and ``update_precision(h, probs)`` are no-ops for heads without one.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import torch
from torch import nn

from model.api import ModelOutput

Task = Literal["multiclass", "multilabel"]
TASKS: tuple[str, ...] = ("multiclass", "multilabel")

__all__ = ["Head", "Task", "TASKS", "HEADS", "register_head", "build_head", "check_task", "entropy", "binary_entropy"]


def check_task(task: str) -> None:
    if task not in TASKS:
        raise ValueError(f"task must be one of {TASKS}, got {task!r}")


def entropy(log_p: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Shannon entropy (nats) from log-probabilities, ``-sum p log p`` along ``dim``."""
    return -(log_p.exp() * log_p).sum(dim)


def binary_entropy(log_q: torch.Tensor, log_1mq: torch.Tensor) -> torch.Tensor:
    """Elementwise Bernoulli entropy (nats) from ``log q`` and ``log(1-q)``."""
    return -(log_q.exp() * log_q + log_1mq.exp() * log_1mq)


class Head(nn.Module):
    """Base class. Subclasses implement ``forward(h [B, in_dim], task) -> ModelOutput``."""

    in_dim: int
    num_classes: int

    def forward(self, h: torch.Tensor, task: Task = "multiclass") -> ModelOutput:  # pragma: no cover
        raise NotImplementedError

    def predict(self, h: torch.Tensor, *, task: Task = "multiclass", num_samples: int | None = None,
                seed: int | torch.Generator | None = None):  # pragma: no cover  -> Prediction
        """Evaluation-time prediction (see the module docstring)."""
        raise NotImplementedError

    def reset_precision(self) -> None:
        """Start a new precision accumulation (no-op without a GP layer)."""

    def update_precision(self, h: torch.Tensor, probs: torch.Tensor | None = None, task: Task = "multiclass") -> None:
        """Add a batch to the Laplace precision (no-op without a GP layer)."""

    @property
    def gp(self):  # -> RandomFeatureGP | None
        return None


class GPHead(Head):
    """A head whose logits come from a random-feature GP layer ``self.gp_layer`` (SNGP, HetSNGP):
    the Laplace precision bookkeeping shared by both."""

    gp_layer: nn.Module

    @property
    def gp(self):  # -> RandomFeatureGP
        return self.gp_layer

    def reset_precision(self) -> None:
        self.gp_layer.reset_precision()

    def update_precision(self, h: torch.Tensor, probs: torch.Tensor | None = None, task: Task = "multiclass") -> None:
        with torch.no_grad():
            phi, mu = self.gp_layer(h)
            self.gp_layer.update_precision(phi, map_probs(mu, task) if probs is None else probs, task)


def map_probs(mu: torch.Tensor, task: str) -> torch.Tensor:
    """Probabilities of the MAP logits ``mu`` [B, K]: softmax (multiclass) or per-anchor sigmoid."""
    return torch.softmax(mu, -1) if task == "multiclass" else torch.sigmoid(mu)


HEADS: dict[str, type[Head]] = {}


def register_head(name: str) -> Callable[[type[Head]], type[Head]]:
    def deco(cls: type[Head]) -> type[Head]:
        if name in HEADS:
            raise ValueError(f"head {name!r} is already registered")
        HEADS[name] = cls
        cls.registry_name = name
        return cls

    return deco


def build_head(name: str, in_dim: int, num_classes: int, **kwargs) -> Head:
    """Build the registered head ``name`` for features of size ``in_dim`` and K = ``num_classes``."""
    try:
        cls = HEADS[name]
    except KeyError:
        raise KeyError(f"unknown head {name!r}; registered: {', '.join(sorted(HEADS))}") from None
    return cls(in_dim=in_dim, num_classes=num_classes, **kwargs)
