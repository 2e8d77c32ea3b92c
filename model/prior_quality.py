"""How good a run's stage-1 prior is: :func:`prior_scores` of its compliance probabilities on the
validation rule labels (Brier, pooled and per-sample AUROC per rule), :func:`prior_quality` for a
run (``metrics.json``'s ``prior_quality``, cached beside the prior).
"""

from __future__ import annotations

import contextlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.config import Config
from model.eval_passes import (
    EVAL_SEED,
    PASS_PRIOR,
    load_prior_model,
    run_prior_path,
    seeded,
    seeded_output,
)
from model.runtime import DistInfo, atomic_write_json
from model.training.context import Context, eval_loader, open_artifacts

__all__ = ["prior_quality", "prior_scores"]


def _row_auroc(q: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Per-row AUROC of scores q [N, K] for binary labels y [N, K] (average ranks for ties);
    NaN for rows with one class only."""
    from scipy.stats import rankdata

    ranks = rankdata(q, axis=1)
    pos = y.sum(1).astype(np.float64)
    neg = y.shape[1] - pos
    with np.errstate(invalid="ignore", divide="ignore"):
        auc = ((ranks * y).sum(1) - pos * (pos + 1) / 2) / (pos * neg)
    auc[(pos == 0) | (neg == 0)] = np.nan
    return auc


def prior_scores(q: np.ndarray, labels: np.ndarray, rule_names: list[str]) -> dict[str, float]:
    """Quality of compliance probabilities q [N, K] against rule labels [N, R, K] (True =
    complies), for every rule and for "all" (the AND of the rules):

    - ``brier/<r>``: mean (q − 1[complies])² over every (sample, anchor);
    - ``auroc/<r>``: AUROC of q for compliance, pooled over the anchors of the samples where r is
      active (some anchor violates it; elsewhere every anchor complies and there is nothing to rank);
    - ``auroc_within/<r>``: the mean over those samples of the per-sample AUROC (does the prior
      rank this scene's compliant anchors above its violating ones?);
    - ``brier_active/<r>``, ``active/<r>``: the Brier score on those samples, their share.
    """
    from sklearn.metrics import roc_auc_score

    comp = np.concatenate([labels, labels.all(1, keepdims=True)], 1)
    q = q.astype(np.float64)
    out: dict[str, float] = {}
    for j, name in enumerate([*rule_names, "all"]):
        y = comp[:, j]
        active = (~y).any(1)
        out[f"active/{name}"] = float(active.mean())
        out[f"brier/{name}"] = float(np.mean((q - y) ** 2))
        qa, ya = q[active], y[active]
        both = 0 < ya.sum() < ya.size
        out[f"brier_active/{name}"] = float(np.mean((qa - ya) ** 2)) if active.any() else math.nan
        out[f"auroc/{name}"] = float(roc_auc_score(ya.ravel(), qa.ravel())) if both else math.nan
        within = _row_auroc(qa, ya) if active.any() else np.array([math.nan])
        out[f"auroc_within/{name}"] = float(np.nanmean(within)) if np.isfinite(within).any() else math.nan
    return out


@torch.no_grad()
def prior_quality(cfg: Config, run_dir: Path, device: torch.device, seed: int = EVAL_SEED,
                  rule_names: list[str] | None = None) -> dict[str, Any] | None:
    """:func:`prior_scores` of the run's stage-1 prior on the validation role (its training city),
    or None for a run without a prior. Cached beside the prior (``prior_quality.json``, keyed by
    the dataset id, the city and the seed), so rows sharing a prior compute it once."""
    from model.data import ArtifactDataset

    prior_path = run_prior_path(Path(run_dir))
    if prior_path is None:
        return None
    manifest = open_artifacts(cfg)
    names = rule_names if rule_names is not None else [r["id"] for r in manifest.get("rules", [])]
    key = {"dataset_id": manifest.get("dataset_id"), "city": cfg.data.train_city, "eval_seed": seed,
           "rules": names}
    cache = prior_path.parent / "prior_quality.json"
    if cache.exists():
        with contextlib.suppress(json.JSONDecodeError, KeyError):
            got = json.loads(cache.read_text())
            if got["key"] == key:
                return got["metrics"]
    ds = ArtifactDataset(cfg.data.artifacts, "val", rules=names or None, city=cfg.data.train_city or None,
                         fraction=1.0, seed=cfg.run.seed)
    model = load_prior_model(cfg, Path(run_dir), ds.anchors.shape[0], device)
    ctx = Context(cfg, device, DistInfo(), None, False)
    qs, labels = [], []
    with seeded(seed + PASS_PRIOR, device):
        for batch in eval_loader(ctx, ds):
            b = batch.to(device)
            qs.append(seeded_output(model, b, "multilabel", seed + PASS_PRIOR).probs.float().cpu().numpy())
            labels.append(batch.rule_labels.numpy())
    metrics = prior_scores(np.concatenate(qs), np.concatenate(labels), names)
    metrics["n_samples"] = len(ds)
    atomic_write_json(cache, {"key": key, "metrics": metrics})
    return metrics
