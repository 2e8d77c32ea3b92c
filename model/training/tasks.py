"""What one training stage optimises and monitors (:class:`StageTask`), and its validation
metrics (:func:`evaluate_task`).

Stage 1 trains multi-label tasks (``kind="multilabel"``): the label is the per-anchor AND of the
task's rules, the loss the independent sigmoid BCE per anchor (``model.losses.rule_bce``), the
monitor the validation ``rule_bce``. A sample without a label for some rule of the task (that
rule raised during labelling) is masked out of the loss and of the validation BCE, never taken as
compliant (:meth:`StageTask.labelled`). Stage 2 trains the multi-class task
:data:`POSTERIOR_TASK` on the ground-truth anchor (``model.losses.anchor_nll``, monitor ``NLL``).
Not to be confused with ``model.heads.Task``, the head's output kind (``"multiclass"`` /
``"multilabel"``), which ``StageTask.kind`` is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import nn
from torch.utils.data import DataLoader

from model.api import Batch, ModelOutput
from model.training.context import Context, unwrap

__all__ = ["POSTERIOR_TASK", "StageTask", "evaluate_task", "float_output"]

#: The task name of stage 2 (what its checkpoints' ``meta.task`` says).
POSTERIOR_TASK = "posterior"


@dataclass
class StageTask:
    """What one training stage optimises and monitors."""

    name: str
    kind: str  # "multilabel" (stage 1) | "multiclass" (stage 2): the head's model.heads.Task
    rule_names: list[str] = field(default_factory=list)  # stage 1: rules ANDed into the label
    monitor: str = "NLL"  # validation key minimised (early stopping, best checkpoint)

    def target(self, batch: Batch) -> torch.Tensor:
        if self.kind == "multilabel":
            from model.losses import unify_rule_labels

            return unify_rule_labels(batch.rule_labels).float()  # [B, K] AND over the task's rules
        return batch.gt_class

    def labelled(self, batch: Batch) -> torch.Tensor:
        """[B] bool: the sample has a label for every rule of the task (stage 1), so its AND
        label is known. A missing label is missing, not compliant: such samples are masked out
        of the stage-1 loss and of the validation BCE (a partial AND would only keep the
        anchors some other rule forbids, a biased label)."""
        if self.kind != "multilabel" or batch.rule_mask is None:
            return torch.ones(len(batch), dtype=torch.bool, device=batch.gt_class.device)
        return batch.rule_mask.all(1)

    def data_loss(self, out: ModelOutput, batch: Batch, reduction: str = "mean") -> torch.Tensor:
        """Stage 1: the Bernoulli NLL averaged over the labelled samples only (0 for a batch
        without any); stage 2: the anchor NLL."""
        from model.losses import anchor_nll, rule_bce

        if self.kind == "multilabel":
            return rule_bce(out, self.target(batch), mask=self.labelled(batch), reduction=reduction)
        return anchor_nll(out, batch.gt_class, reduction=reduction)


def evaluate_task(ctx: Context, model: nn.Module, task: StageTask, loader: DataLoader,
                  anchors: torch.Tensor) -> dict[str, float]:
    """Validation metrics: the stage-1 BCE over the labelled samples (and their count), or the
    full stage-2 metric suite (``model.metrics.MetricSuite``)."""
    from model.metrics import MetricSuite

    model.eval()
    suite = MetricSuite(anchors) if task.kind == "multiclass" else None
    bce_sum, n = 0.0, 0
    with torch.no_grad():
        for batch in loader:
            batch = batch.to(ctx.device)
            with ctx.autocast():
                out = unwrap(model)(batch, task=task.kind)
            out = float_output(out)
            if suite is not None:
                suite.update(out.probs, batch.future, batch.gt_class,
                             epistemic=out.epistemic, aleatoric=out.aleatoric)
            else:  # masked: only samples labelled for every rule of the task count
                bce_sum += float(task.data_loss(out, batch, reduction="sum"))
                n += int(task.labelled(batch).sum())
    if suite is not None:
        return suite.compute()
    return {"rule_bce": bce_sum / n if n else math.nan, "n_labelled": float(n)}


def float_output(out: ModelOutput) -> ModelOutput:
    """``out`` in float32 (AMP outputs; losses and metrics are computed in float32)."""
    return ModelOutput(out.logits.float(), out.probs.float(), out.epistemic.float(),
                       out.aleatoric.float(), out.details)
