"""Typed containers shared by the model, the data loader and the trainer.

Shapes: B batch, K anchors (classes), T = 12 future steps, H x W raster, S state dims (3).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import torch


@dataclass
class Batch:
    """One batch read from a `shift-label build` artifact directory (see ARTIFACTS.md).

    Attributes:
        image: [B, 3, H, W] float32 in [0, 1] (uint8 raster / 255; the reference feeds 0..255).
        state: [B, 3] float32 (velocity, acceleration, yaw rate; NaN already replaced by 0).
        future: [B, T, 2] float32 ground-truth future in the agent frame.
        gt_class: [B] int64 closest anchor by mean point-wise L2.
        rule_labels: [B, R, K] bool compliance per selected rule (R may be 0), order = `rule_names`.
        sample_idx: [B] int64 row of samples.parquet.
        city_is_boston: [B] bool.
        rule_mask: [B, R] bool, True where the (sample, rule) label exists (a rule that raised
            during labelling leaves no label; ``rule_labels`` is all-True there); None = all.
    """

    image: torch.Tensor
    state: torch.Tensor
    future: torch.Tensor
    gt_class: torch.Tensor
    rule_labels: torch.Tensor
    sample_idx: torch.Tensor
    city_is_boston: torch.Tensor
    rule_mask: torch.Tensor | None = None

    def to(self, device: torch.device | str, non_blocking: bool = False) -> Batch:
        def move(t: torch.Tensor | None) -> torch.Tensor | None:
            return None if t is None else t.to(device, non_blocking=non_blocking)

        return Batch(**{f.name: move(getattr(self, f.name)) for f in fields(self)})

    def __len__(self) -> int:
        return int(self.image.shape[0])


@dataclass
class ModelOutput:
    """What every head returns.

    Attributes:
        logits: [B, K] the logits the training loss uses (for the het head: log of the MC-mean
            probability, so that softmax(logits) == probs).
        probs: [B, K] predictive class probabilities.
        epistemic: [B] epistemic uncertainty (definition per head, see its docstring), or zeros.
        aleatoric: [B] aleatoric uncertainty, or zeros.
        details: optional named per-sample extras ([B] each unless stated), e.g.
            ``gp_variance``, ``mutual_information``, ``expected_entropy``,
            ``predictive_entropy`` (see each head's docstring). Never needed by a loss.

    For ``task="multilabel"`` ``probs`` are independent per-anchor Bernoulli probabilities
    (rows do not sum to one) and ``sigmoid(logits) == probs``.
    """

    logits: torch.Tensor
    probs: torch.Tensor
    epistemic: torch.Tensor
    aleatoric: torch.Tensor
    details: dict[str, torch.Tensor] = field(default_factory=dict)
