"""A whole run (``shift-train run``): stage 1 when the model uses a rule prior
(``model.config.MODELS``), then stage 2 regularised by it. Every input is checked before --out
is touched (ranges, artifacts, training-set size, and for a model with a prior the rule sets).
With ``prior_cache`` the prior is trained (or reused) under PRIOR_CACHE/<stage1_key>
(``model.training.identity.stage1_key``), so the models of an experiment that need the same
prior share it; without, under OUT/stage1/.
"""

from __future__ import annotations

from pathlib import Path

from model.config import Config
from model.training.checks import check_out_dir, check_ranges, check_train_size
from model.training.context import open_artifacts
from model.training.identity import stage1_key
from model.training.loop import FitResult, StopHook
from model.training.stage1 import run_stage1, stage1_tasks
from model.training.stage2 import run_stage2

__all__ = ["run_full"]


def run_full(cfg: Config, out_dir: Path, *, resume: bool = False, prior_cache: Path | None = None,
             stop_at: StopHook | None = None) -> tuple[FitResult, Path | None]:
    """Stage 1 (if the model uses a prior; cached by `stage1_key` under prior_cache) + stage 2."""
    check_ranges(cfg)
    manifest = open_artifacts(cfg)  # a bad artifact dir is refused before --out is touched
    check_train_size(cfg)  # so is a training set of one sample
    if cfg.model.uses_prior:
        stage1_tasks(cfg, manifest)  # and rule sets the artifacts do not define
    check_out_dir(out_dir)
    prior_path = None
    if cfg.model.uses_prior:
        s1_dir = (prior_cache / stage1_key(cfg, manifest)) if prior_cache else out_dir / "stage1"
        prior_path = run_stage1(cfg, s1_dir, resume=resume or prior_cache is not None,
                                stop_at=stop_at)
    return run_stage2(cfg, out_dir, prior_path, resume=resume,
                      stop_at=stop_at), prior_path
