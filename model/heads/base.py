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

What a head declares for the trainer (class attributes; adding a head is its file and one
``@register_head(name, models=...)``, plus, for a head shipped in this package, its import in
``model/heads/__init__.py``; nothing else):

* ``config_keys``: the flat ``model.*`` keys it consumes, ``{key: model.config.ConfigKey}`` (the
  default, the valid range, the constructor argument it feeds, whether a prior must match it).
  The config accepts and defaults them (``model.config.model_keys``), ``check_ranges`` checks
  them, ``model.builders.build_model`` passes them to the constructor (:meth:`Head.config_kwargs`).
  A key two heads share is one ``ConfigKey`` object (e.g. :data:`GP_KEYS`).
* ``prior_modules``: the submodules whose parameters a stage-1 prior's mode initialises
  (``model.priors.init_from_prior``; :meth:`Head.prior_prefixes`); ``noise_modules``: those it
  initialises only with ``include_het=True`` (no prior is placed on them).
* ``models`` (arguments of :func:`register_head`): the ``model.name`` values it backs, each with
  whether stage 1 trains a rule prior for it and its table label (``model.config.MODELS``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any, ClassVar, Literal

import torch
from torch import nn

from model.api import ModelOutput
from model.config import TRUNK_KEYS, ConfigKey, register_model, unregister_model

Task = Literal["multiclass", "multilabel"]
TASKS: tuple[str, ...] = ("multiclass", "multilabel")

__all__ = ["Head", "GPHead", "GP_KEYS", "Task", "TASKS", "HEADS", "register_head", "unregister_head", "build_head",
           "declared_keys", "check_task", "entropy", "binary_entropy", "map_probs"]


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
    """Base class. Subclasses implement ``forward(h [B, in_dim], task) -> ModelOutput`` and declare
    ``config_keys`` / ``prior_modules`` / ``noise_modules`` (see the module docstring)."""

    in_dim: int
    num_classes: int
    config_keys: ClassVar[Mapping[str, ConfigKey]] = {}
    prior_modules: ClassVar[tuple[str, ...]] = ()
    noise_modules: ClassVar[tuple[str, ...]] = ()

    @classmethod
    def config_kwargs(cls, model_cfg: Any) -> dict[str, Any]:
        """Constructor keyword arguments from a ``model.config.ModelConfig``: ``{ConfigKey.arg:
        model_cfg.<key>}`` for every key of ``config_keys``."""
        return {spec.arg or key: getattr(model_cfg, key) for key, spec in cls.config_keys.items()}

    @classmethod
    def prior_prefixes(cls, include_noise: bool = False) -> tuple[str, ...]:
        """State-dict prefixes of the parameters a prior's ``head_state`` initialises:
        ``prior_modules`` (and ``noise_modules`` with ``include_noise``)."""
        return tuple(f"{m}." for m in (*cls.prior_modules, *(cls.noise_modules if include_noise else ())))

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


#: The ``model.*`` keys of the random-feature GP layer (``model.heads.gp.RandomFeatureGP``), shared
#: by the GP heads.
GP_KEYS: dict[str, ConfigKey] = {
    # random Fourier features D
    "rff_dim": ConfigKey(1024, arg="num_features", check=lambda v: v >= 1, want=">= 1", binds_prior=True),
    # initial precision ridge·I of the uninformed GP prior
    "gp_ridge": ConfigKey(1.0, arg="ridge", check=lambda v: v > 0, want="> 0"),
    # GP output scale a: kernel a²·k (model.heads.gp; reference ≈ √(D/2))
    "gp_amplitude": ConfigKey(1.0, arg="amplitude", check=lambda v: v > 0, want="> 0", binds_prior=True),
}


class GPHead(Head):
    """A head whose logits come from a random-feature GP layer ``self.gp_layer`` (SNGP, HetSNGP):
    the Laplace precision bookkeeping shared by both, the GP's ``model.*`` keys, and the prior's
    mapping: a prior initialises the GP output weights ``beta`` and the input LayerNorm."""

    gp_layer: nn.Module
    config_keys = GP_KEYS
    prior_modules = ("gp_layer.beta", "gp_layer.norm")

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


def declared_keys() -> dict[str, ConfigKey]:
    """The ``model.*`` keys of every registered head, in registration order
    (``model.config.model_keys`` adds the trunk's)."""
    out: dict[str, ConfigKey] = {}
    for cls in HEADS.values():
        for key, spec in cls.config_keys.items():
            out.setdefault(key, spec)
    return out


def register_head(name: str, *, models: Mapping[str, Mapping[str, Any]] | None = None
                  ) -> Callable[[type[Head]], type[Head]]:
    """Class decorator: register a :class:`Head` subclass as ``name`` (:data:`HEADS`) and the models
    it backs, ``models={model name: {"uses_prior": bool, "label": str}}`` (``model.config.MODELS``).
    Its ``config_keys`` may not be trunk keys, and a key another head declares too must be the
    same ``ConfigKey`` (one default, one range)."""

    def deco(cls: type[Head]) -> type[Head]:
        if name in HEADS:
            raise ValueError(f"head {name!r} is already registered")
        known = declared_keys()
        for key, spec in cls.config_keys.items():
            if key in TRUNK_KEYS:
                raise ValueError(f"head {name!r} declares model.{key}, a key of the trunk (model.config.TRUNK_KEYS)")
            if key in known and known[key] != spec:
                raise ValueError(f"head {name!r} declares model.{key} unlike an earlier head: share one ConfigKey")
        for model_name, spec in (models or {}).items():
            register_model(model_name, head=name, uses_prior=spec["uses_prior"], label=spec["label"])
        HEADS[name] = cls
        cls.registry_name = name
        return cls

    return deco


def unregister_head(name: str) -> None:
    """Remove the head ``name`` and its models (e.g. a head a test registered for itself)."""
    HEADS.pop(name)
    unregister_model(head=name)


def build_head(name: str, in_dim: int, num_classes: int, **kwargs) -> Head:
    """Build the registered head ``name`` for features of size ``in_dim`` and K = ``num_classes``."""
    try:
        cls = HEADS[name]
    except KeyError:
        raise KeyError(f"unknown head {name!r}; registered: {', '.join(sorted(HEADS))}") from None
    return cls(in_dim=in_dim, num_classes=num_classes, **kwargs)
