"""How evaluation predicts: every pass that draws Monte-Carlo noise starts from its own generator
state derived from the evaluation seed (:func:`seeded`, with the offsets ``PASS_*``, so no two
passes share a noise stream; torch's global generator, forked, so the caller's RNG is untouched),
and heads with a seeded, batch-invariant ``predict(features, ..., seed=...)`` are called through
it (:func:`seeded_output`). Also the run's config (:func:`load_run_config`), its stage-1 prior as
a model (:func:`load_prior_model`) and the validation pass of the post-hoc calibration
(:func:`validation_pass`). Used by ``model.evaluate``, ``model.prior_quality`` and
``model.predictor``.
"""

from __future__ import annotations

import contextlib
import inspect
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from model.api import Batch, ModelOutput
from model.builders import build_model, set_temperature
from model.config import Config, config_from_dict
from model.training.context import Context, eval_loader, head_of, unwrap
from model.training.errors import TrainingError

__all__ = ["EVAL_SEED", "PASS_PRIOR", "PASS_TEST", "PASS_VAL", "load_run_config", "load_prior_model", "run_prior_path",
           "seeded", "seeded_output", "seeded_predict", "validation_log_probs", "validation_pass"]

#: Default evaluation seed (recorded as ``eval_seed`` in metrics.json).
EVAL_SEED = 0
#: Offsets of the seeded passes, so that no two passes share a noise stream.
PASS_TEST, PASS_VAL, PASS_PRIOR = 0, 1, 2


def load_run_config(run_dir: Path) -> Config:
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise TrainingError(f"{run_dir} is not a run directory (no config.json); "
                            "pass the --out folder of `shift-train run`")
    from model.runtime import first_line

    fix = (f"{path} is the resolved config `shift-train` writes beside a run: restore it, or re-train into a new "
           "--out")
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise TrainingError(f"{path} is not valid JSON ({type(e).__name__}: {first_line(e)}); {fix}") from None
    if not isinstance(d, dict):
        raise TrainingError(f"{path} is not a JSON object (it holds a {type(d).__name__}); {fix}")
    return config_from_dict(d)


@contextlib.contextmanager
def seeded(seed: int, device: torch.device):
    """Run the block from torch's generator state ``manual_seed(seed)``; the caller's state is
    restored afterwards (CPU, and the device's CUDA generator)."""
    devices = [device.index or 0] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        yield


def seeded_predict(model: nn.Module, task: str) -> tuple[Any, dict[str, Any]] | None:
    """``(head.predict, its keyword arguments but the seed)`` when the head has a seeded
    ``predict`` for ``task``, else None."""
    predict = getattr(head_of(model), "predict", None)
    if not callable(predict):
        return None
    params = inspect.signature(predict).parameters
    if "seed" not in params or ("task" not in params and task != "multiclass"):
        return None
    return predict, ({"task": task} if "task" in params else {})


def seeded_output(model: nn.Module, batch: Batch, task: str, seed: int) -> ModelOutput:
    """The model's prediction for ``batch``: through the head's seeded, batch-invariant
    ``predict(features, ..., seed=...)`` when the head has one (for this task), else the plain
    forward pass (MC noise from torch's global generator; run it inside :func:`seeded`)."""
    found = seeded_predict(model, task)
    if found is None:
        return model(batch, task=task)
    predict, kw = found
    pred = predict(unwrap(model).features(batch), seed=seed, **kw)
    return pred.to_model_output() if hasattr(pred, "to_model_output") else pred


def run_prior_path(run_dir: Path) -> Path | None:
    meta = json.loads((run_dir / "run.json").read_text()) if (run_dir / "run.json").exists() else {}
    prior_path = meta.get("prior")
    if not prior_path or not (Path(prior_path) / "prior.json").exists():
        return None
    return Path(prior_path)


def load_prior_model(cfg: Config, run_dir: Path, num_anchors: int, device: torch.device) -> nn.Module | None:
    prior_path = run_prior_path(run_dir)
    if prior_path is None:
        return None
    from model.priors import Prior, init_from_prior

    model = build_model(cfg, num_anchors)
    init_from_prior(model, Prior.load(prior_path), include_het=True)
    set_temperature(model, cfg.stage1.temperature)
    return model.to(device).eval()


def validation_log_probs(ctx: Context, model: nn.Module, cfg: Config,
                         seed: int = EVAL_SEED) -> tuple[torch.Tensor, torch.Tensor]:
    """``(log p [N, K], gt_class [N])`` of the model's predictive distribution on the validation
    role (the training city, as in training), for post-hoc calibration; seeded by ``seed``."""
    lp, y, _ = validation_pass(ctx, model, cfg, seed)
    return lp, y


@torch.no_grad()
def validation_pass(ctx: Context, model: nn.Module, cfg: Config,
                    seed: int = EVAL_SEED) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
    """:func:`validation_log_probs` and the validation samples' ``sample_idx`` [N]."""
    from model.data import ArtifactDataset

    ds = ArtifactDataset(cfg.data.artifacts, "val", city=cfg.data.train_city or None, fraction=1.0,
                         seed=cfg.run.seed)
    if len(ds) == 0:
        raise TrainingError(f"eval.calibrate={cfg.eval.calibrate!r} needs validation samples, but the val "
                            f"role of {cfg.data.artifacts} is empty; use --set eval.calibrate=none")
    lps, ys = [], []
    with seeded(seed + PASS_VAL, ctx.device):
        for batch in eval_loader(ctx, ds):
            b = batch.to(ctx.device)
            out = seeded_output(model, b, "multiclass", seed + PASS_VAL)
            lps.append(torch.log_softmax(out.logits.float(), -1).cpu())
            ys.append(b.gt_class.cpu())
    return torch.cat(lps), torch.cat(ys), ds.sample_idx.copy()
