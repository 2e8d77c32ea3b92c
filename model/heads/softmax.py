"""CoverNet baseline head: one linear layer to K anchor logits (no ReLU on the logits).

* multiclass: ``probs = softmax(logits)``; ``epistemic = 0`` (a deterministic network has no
  parameter uncertainty); ``aleatoric = H[p]`` (predictive entropy, nats).
* multilabel: ``probs = sigmoid(logits)`` per anchor; ``aleatoric`` = mean Bernoulli entropy.

:meth:`SoftmaxHead.predict` returns the same as a typed :class:`~model.heads.predictive.Prediction`
(``total = aleatoric``, ``mutual_information = 0``; deterministic, ``seed`` is accepted and unused).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from model.api import ModelOutput
from model.heads.base import Head, Task, binary_entropy, check_task, entropy, register_head
from model.heads.predictive import Prediction


@register_head("softmax", models={"covernet": {"uses_prior": False, "label": "CoverNet"}})
class SoftmaxHead(Head):
    """No ``model.*`` keys of its own and no GP layer, so no prior can be made from it or bind it."""

    def __init__(self, in_dim: int, num_classes: int, bias: bool = True):
        super().__init__()
        self.in_dim, self.num_classes = in_dim, num_classes
        self.linear = nn.Linear(in_dim, num_classes, bias=bias)

    def forward(self, h: torch.Tensor, task: Task = "multiclass") -> ModelOutput:
        check_task(task)
        logits = self.linear(h)
        zeros = logits.new_zeros(logits.shape[0])
        if task == "multiclass":
            log_p = F.log_softmax(logits, -1)
            ent = entropy(log_p)
            return ModelOutput(logits, log_p.exp(), zeros, ent, {"predictive_entropy": ent})
        log_q, log_1mq = F.logsigmoid(logits), F.logsigmoid(-logits)
        return ModelOutput(logits, log_q.exp(), zeros, binary_entropy(log_q, log_1mq).mean(-1))

    def predict(self, h: torch.Tensor, *, task: Task = "multiclass", num_samples: int | None = None,
                seed: int | torch.Generator | None = None, **_) -> Prediction:
        """Deterministic: the forward pass as a :class:`Prediction` (no epistemic part)."""
        out = self.forward(h, task)
        zeros = out.epistemic
        return Prediction(probs=out.probs, logits=out.logits, mean_logits=out.logits, total=out.aleatoric,
                          aleatoric=out.aleatoric, mutual_information=zeros, epistemic=zeros, task=task,
                          estimator="exact", num_samples=0, gp_samples=0, seed=seed if isinstance(seed, int) else None)
