"""Stage 2 (posterior, paper Sec. III-C): anchor NLL on the ground-truth anchor + the prior
penalty (λ_GP/N)·½·tr(Δβ Σ̃⁻¹ Δβᵀ) + (λ_NN/N)·½·‖θ_NN − θ̃_NN‖² (β, Δβ [K, D]; Eq. 2/4,
quadratic, not the reference's quartic form; ``model.priors.PriorPenalty``). The GP precision
starts each epoch at γ_GP Σ̃⁻¹ (Eq. 3) and accumulates Σ p(1−p) φφᵀ during the epoch; the
selected (best) epoch's precision, restored from best.pt, is the posterior. The network is
initialised from the prior by default (``stage2.init_from_prior``; the reference starts from
random weights, ``--from-scratch``).
Models without a prior train the same task without the penalty. Trains in OUT/stage2/
(``model.training.loop.fit``); OUT/run.json records the run identity.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from model.builders import build_model, build_penalty, prior_mismatch
from model.config import Config
from model.runtime import seed_everything
from model.training.checks import check_out_dir, check_ranges, check_train_size
from model.training.context import Context, make_dataset, open_artifacts, unwrap
from model.training.errors import TrainingError
from model.training.identity import check_resumable, run_identity, write_run_metadata
from model.training.loop import FitResult, StopHook, fit
from model.training.tasks import POSTERIOR_TASK, StageTask

__all__ = ["run_stage2"]


def run_stage2(cfg: Config, out_dir: Path, prior_path: Path | None = None, *,
               resume: bool = False, stop_at: StopHook | None = None) -> FitResult:
    """Train the posterior on the ground-truth anchors (regularised by the prior if given)."""
    from model.priors import Prior, init_from_prior

    check_ranges(cfg)
    ctx = Context.create(cfg)
    seed_everything(cfg.run.seed + 1, cfg.run.deterministic)  # stage 2 draws its own streams
    manifest = open_artifacts(cfg)
    check_train_size(cfg)
    check_out_dir(out_dir)
    if resume:  # before run.json is rewritten: a finished run of another config is not "done"
        check_resumable(out_dir, run_identity(cfg, manifest))
    if cfg.model.uses_prior and prior_path is None:
        raise TrainingError(f"model {cfg.model.name} needs a stage-1 prior: pass --prior with the prior directory "
                            "of `shift-train stage1` (its OUT/prior) or use `shift-train run`")
    train_ds = make_dataset(cfg, "train", city=cfg.data.train_city)
    val_ds = make_dataset(cfg, "val", city=cfg.data.train_city)
    anchors = train_ds.anchors
    model = build_model(cfg, anchors.shape[0]).to(ctx.device)
    penalty = None
    prior_info: dict[str, Any] = {}
    if prior_path is not None:
        prior = Prior.load(prior_path, expected_data_hashes={"dataset_id": str(manifest.get("dataset_id"))})
        if prior_mismatch(prior, cfg):
            raise TrainingError(f"prior {prior_path} was trained with another model config "
                                f"({prior_mismatch(prior, cfg)}); re-run stage 1 with this preset")
        # RFF copied always, precision starts at γ Σ̃⁻¹; weights from the prior unless from scratch
        init_from_prior(unwrap(model), prior, gamma_gp=cfg.stage2.gamma_gp,
                        init_weights=cfg.stage2.init_from_prior)
        penalty = build_penalty(prior, cfg.stage2, len(train_ds)).to(ctx.device)
        prior_info = {"prior": str(prior_path), "prior_tasks": prior.tasks,  # None: a prior that predates the field
                      "rules_not_in_prior": prior.meta.get("rules_not_in_prior")}
    if ctx.dist.is_main:
        write_run_metadata(out_dir, cfg, manifest, {"stage": 2, "n_train": len(train_ds), **prior_info})
    stage = cfg.stage2
    lr = stage.resolved_lr(cfg.data.fraction)
    stage_cfg = type(stage)(**{**stage.__dict__, "lr": lr})
    return fit(ctx, model, StageTask(POSTERIOR_TASK, "multiclass", monitor="NLL"), stage_cfg,
               cfg.batch_size("stage2"), train_ds, val_ds, anchors, out_dir / "stage2",
               penalty=penalty, resume=resume,
               stop_at=stop_at, label=f"stage2 {cfg.model.name}")
