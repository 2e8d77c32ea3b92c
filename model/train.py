"""The training entry points under their older import path: a facade over ``model.training``
(two-stage training; the package docstring describes the whole), ``model.builders`` and
``model.checkpoint``. New code imports from those modules; everything listed in ``__all__``
is re-exported from them unchanged.
"""

from __future__ import annotations

from model.builders import (
    build_model,
    build_optimizer,
    build_penalty,
    prior_mismatch,
    set_temperature,
)
from model.checkpoint import load_checkpoint, load_trained, load_weights
from model.training.checks import check_out_dir, check_ranges, check_train_size
from model.training.context import (
    Context,
    eval_loader,
    gp_of,
    head_of,
    make_dataset,
    open_artifacts,
    train_loader,
    unwrap,
)
from model.training.errors import StopTraining, TrainingError, TrainingInterrupted
from model.training.full import run_full
from model.training.identity import (
    check_resumable,
    identity_mismatch,
    run_identity,
    stage1_identity,
    stage1_key,
    write_run_metadata,
)
from model.training.loop import FitResult, fit
from model.training.stage1 import run_stage1, stage1_plan, stage1_tasks
from model.training.stage2 import run_stage2
from model.training.tasks import POSTERIOR_TASK, StageTask, evaluate_task

__all__ = [
    "POSTERIOR_TASK",
    "Context",
    "FitResult",
    "StageTask",
    "StopTraining",
    "TrainingError",
    "TrainingInterrupted",
    "build_model",
    "build_optimizer",
    "build_penalty",
    "check_out_dir",
    "check_ranges",
    "check_resumable",
    "check_train_size",
    "eval_loader",
    "evaluate_task",
    "fit",
    "gp_of",
    "head_of",
    "identity_mismatch",
    "load_checkpoint",
    "load_trained",
    "load_weights",
    "make_dataset",
    "open_artifacts",
    "prior_mismatch",
    "run_full",
    "run_identity",
    "run_stage1",
    "run_stage2",
    "set_temperature",
    "stage1_identity",
    "stage1_key",
    "stage1_plan",
    "stage1_tasks",
    "train_loader",
    "unwrap",
    "write_run_metadata",
]
