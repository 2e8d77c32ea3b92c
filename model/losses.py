"""Training losses for the two stages.

* :func:`anchor_nll` (stage 2, paper Sec. III-A): categorical NLL of the ground-truth anchor,
  ``mean_i -log p(y_i | x_i)`` with ``p = softmax(logits)``. For the het head the logits are
  ``log p_bar`` (the log MC-mean probability), so this is ``-log p_bar_y`` exactly, with no
  clipping (the reference clips p to [1e-7, 1 - 1e-7]).
* :func:`rule_bce` (stage 1, paper Sec. III-D): independent per-anchor Bernoulli likelihoods,
  ``mean_i sum_k BCE(y_ik, sigmoid(logit_ik))``: summed over the K anchors, averaged over the
  batch (the reference's scale, K x its class-mean). Heads produce these logits for
  ``task="multilabel"``.
* :func:`coupled_rule_bce` is the *reference's* stage-1 loss, ``q_k = sigmoid(log p_bar_k) =
  p_bar_k / (1 + p_bar_k)`` of a softmax distribution: kept only to document (and test) why it
  is wrong. Since ``sum_k p_bar_k = 1``, ``q_k <= 1/2`` and ``sum_k q_k < 1``: it cannot fit
  two compliant anchors.
* :func:`unify_rule_labels`: the per-anchor AND over the selected rules (ARTIFACTS.md).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from model.api import ModelOutput

__all__ = ["anchor_nll", "rule_bce", "coupled_rule_bce", "unify_rule_labels"]


def _logits(x: ModelOutput | torch.Tensor) -> torch.Tensor:
    return x.logits if isinstance(x, ModelOutput) else x


def anchor_nll(output: ModelOutput | torch.Tensor, gt_class: torch.Tensor, reduction: str = "mean") -> torch.Tensor:
    """``-log p_y``: ``output`` is a ModelOutput (multiclass) or logits ``[B, K]``; ``gt_class [B]``."""
    return F.cross_entropy(_logits(output), gt_class.long(), reduction=reduction)


def unify_rule_labels(rule_labels: torch.Tensor) -> torch.Tensor:
    """``[B, R, K]`` bool -> ``[B, K]`` bool: anchor complies with every selected rule."""
    if rule_labels.dim() != 3:
        raise ValueError(f"rule_labels must be [B, R, K], got shape {tuple(rule_labels.shape)}")
    if rule_labels.shape[1] == 0:
        raise ValueError("no rules selected: rule_labels has R = 0 (pass rules=... to ArtifactDataset)")
    return rule_labels.all(dim=1)


def rule_bce(
    output: ModelOutput | torch.Tensor,
    labels: torch.Tensor,
    mask: torch.Tensor | None = None,
    reduction: str = "mean",
) -> torch.Tensor:
    """Independent Bernoulli NLL, summed over anchors, averaged over the (labelled) batch.

    Args:
        output: ModelOutput of ``task="multilabel"`` or its logits ``[B, K]``.
        labels: ``[B, K]`` bool/0-1 compliance, or ``[B, R, K]`` (unified by AND over R).
        mask: optional ``[B]`` or ``[B, R]`` (``Batch.rule_mask``) bool: samples lacking a label
            for any selected rule are left out of the mean.
        reduction: ``"mean"`` (over kept samples) | ``"sum"`` | ``"none"`` (``[B]``, 0 where masked).
    """
    if labels.dim() == 3:
        labels = unify_rule_labels(labels)
    logits = _logits(output)
    per_sample = F.binary_cross_entropy_with_logits(logits, labels.to(logits.dtype), reduction="none").sum(-1)
    if mask is not None:
        keep = (mask.all(-1) if mask.dim() == 2 else mask).to(per_sample.dtype)
        per_sample = per_sample * keep
        n = keep.sum().clamp_min(1.0)
    else:
        n = per_sample.new_tensor(float(per_sample.shape[0]))
    if reduction == "none":
        return per_sample
    return per_sample.sum() if reduction == "sum" else per_sample.sum() / n


def coupled_rule_bce(multiclass_logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """The reference's softmax-coupled stage-1 loss (for comparison only; do not train with it).

    ``q = sigmoid(log softmax(logits)) = p / (1 + p)``, clipped to [1e-6, 1] as the reference
    does; BCE summed over anchors, averaged over the batch.
    """
    if labels.dim() == 3:
        labels = unify_rule_labels(labels)
    log_p = F.log_softmax(multiclass_logits, -1)
    q = torch.sigmoid(log_p).clamp(1e-6, 1.0)
    y = labels.to(q.dtype)
    return -(y * q.log() + (1 - y) * torch.log1p(-q.clamp(max=1 - 1e-6))).sum(-1).mean()
