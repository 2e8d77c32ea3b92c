"""Stage 1 (rule prior, paper Sec. III-D): the network learns which anchors comply with the
traffic rules, a multi-label task with independent sigmoid BCE per anchor
(``model.losses.rule_bce``; masked labels: ``model.training.tasks.StageTask``).

Which rules of the build each task trains on comes from the manifest's rule sets
(:func:`stage1_plan`, ``model.rule_sets.plan_stage1``):

- unified: one task whose label is the per-anchor AND of the rules of ``stage1.rule_sets``
  (naming both paper sets: every rule of the build);
- chained: one task per rule set, in order; task t starts from task t-1's weights and is
  regularised by its posterior (``PriorPenalty``, N = training-set size), and its GP precision
  starts at γ P_{t-1} (P_t = γ P_{t-1} + Σ φφᵀ).

The final task's posterior (β̃, Σ̃⁻¹, θ̃_NN) is saved as the ``Prior`` (OUT/prior/: prior.pt +
prior.json); each task trains in OUT/task<i>-<name>/ (``model.training.loop.fit``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from model.builders import build_model, build_penalty
from model.config import Config
from model.runtime import seed_everything
from model.training.checks import check_out_dir, check_ranges, check_train_size
from model.training.context import Context, make_dataset, open_artifacts, unwrap
from model.training.errors import TrainingError
from model.training.identity import check_resumable, stage1_identity, write_run_metadata
from model.training.loop import StopHook, fit
from model.training.tasks import StageTask

__all__ = ["run_stage1", "stage1_plan", "stage1_tasks"]


def stage1_plan(cfg: Config, manifest: dict[str, Any]):
    """Which rules of the build each stage-1 task trains on, and which none does
    (:func:`model.rule_sets.plan_stage1`: the paper's unified prior covers every rule of the build)."""
    from model.rule_sets import RuleSetError, plan_stage1

    try:
        return plan_stage1(cfg.stage1.mode, cfg.stage1.rule_sets, manifest)
    except RuleSetError as exc:
        raise TrainingError(str(exc)) from None


def stage1_tasks(cfg: Config, manifest: dict[str, Any]) -> list[StageTask]:
    plan = stage1_plan(cfg, manifest)
    return [StageTask(name, "multilabel", rules, monitor="rule_bce")
            for name, rules in zip(plan.task_names(), plan.groups, strict=True)]


def _say_rule_coverage(plan, manifest: dict[str, Any]) -> None:
    """One ``warning:`` line naming the rules of the build no stage-1 task trains on; one ``note:``
    line naming the rules of other sets the unified prior covers."""
    from rich.console import Console

    from model.rule_sets import left_out_message

    err = Console(stderr=True)
    if plan.joined:
        err.print(f"note: the unified prior covers every rule of the build, also {', '.join(plan.joined)} "
                  f"(task {plan.task_names()[0]})", highlight=False, markup=False, soft_wrap=True)
    if plan.left_out:
        err.print(left_out_message(plan, manifest), highlight=False, markup=False, soft_wrap=True)


def run_stage1(cfg: Config, out_dir: Path, *, resume: bool = False,
               stop_at: StopHook | None = None) -> Path:
    """Train the rule prior; returns its directory OUT/prior (prior.pt + prior.json)."""
    from model.priors import Prior, init_from_prior

    check_ranges(cfg)
    ctx = Context.create(cfg)
    seed_everything(cfg.run.seed, cfg.run.deterministic)
    manifest = open_artifacts(cfg)
    check_train_size(cfg)
    tasks = stage1_tasks(cfg, manifest)  # (an unknown rule set: refused before --out is created)
    plan = stage1_plan(cfg, manifest)
    check_out_dir(out_dir)
    prior_dir = out_dir / "prior"
    identity = stage1_identity(cfg, manifest)
    if ctx.dist.is_main:
        _say_rule_coverage(plan, manifest)  # also when a finished prior is reused below
    if resume:
        check_resumable(out_dir, identity)
        if (prior_dir / "prior.json").exists():
            _check_prior_readable(prior_dir, manifest)
            return prior_dir
    if ctx.dist.is_main:
        write_run_metadata(out_dir, cfg, manifest, {"stage": 1, "tasks": [t.name for t in tasks],
                                                    "prior_rules": list(dict.fromkeys(r for g in plan.groups for r in g)),
                                                    "rules_not_in_prior": plan.left_out}, identity=identity)
    first = make_dataset(cfg, "val", tasks[0].rule_names, city=cfg.data.train_city)
    anchors = first.anchors
    model = build_model(cfg, anchors.shape[0]).to(ctx.device)
    prior = None
    hashes = {"dataset_id": str(manifest.get("dataset_id"))}
    for i, task in enumerate(tasks):
        train_ds = make_dataset(cfg, "train", task.rule_names, city=cfg.data.train_city)
        val_ds = make_dataset(cfg, "val", task.rule_names, city=cfg.data.train_city)
        for ds in (train_ds, val_ds):
            _check_labelled(ctx, task, ds)
        penalty = None
        if prior is not None:  # chained: start from and regularise by the previous posterior
            init_from_prior(unwrap(model), prior, gamma_gp=cfg.stage1.gamma_gp)
            penalty = build_penalty(prior, cfg.stage1, len(train_ds)).to(ctx.device)
        fit(ctx, model, task, cfg.stage1, cfg.batch_size("stage1"), train_ds, val_ds, anchors,
            out_dir / f"task{i}-{task.name}", penalty=penalty, resume=resume,
            stop_at=stop_at, label=f"stage1 {task.name}")
        prior = Prior.from_model(unwrap(model), tasks=[*(prior.tasks if prior else []), task.name],
                                 data_hashes=hashes, config=cfg.to_dict()["model"],
                                 meta={"rules": task.rule_names, "seed": cfg.run.seed,
                                       "rules_not_in_prior": plan.left_out})
    assert prior is not None
    if ctx.dist.is_main:
        prior.save(prior_dir)
    ctx.barrier()
    return prior_dir


def _check_labelled(ctx: Context, task: StageTask, ds) -> None:
    """Stage 1 trains only on samples labelled for every rule of the task: none at all is an
    error naming the rules; a partial coverage is reported (those samples are masked)."""
    full = ds.rule_mask.all(1)
    where = f"{ds.role!r} samples of {ds.root}"
    if len(ds) and not full.any():
        raise TrainingError(
            f"{task.name}: none of the {len(ds)} {where} has a label for every rule of {task.rule_names} "
            f"(coverage {', '.join(f'{r} {c:.0%}' for r, c in ds.label_coverage().items())}): fix the failing "
            "rules and re-run `shift-label build`, or train on other rule sets (--set stage1.rule_sets=...)")
    missing = int((~full).sum())
    if missing and ctx.dist.is_main:
        from rich.console import Console

        worst = ", ".join(f"{r} {c:.0%}" for r, c in ds.label_coverage().items() if c < 1.0)
        Console(stderr=True).print(
            f"note: {task.name}: {missing} of {len(ds)} {where} lack a label for some rule (labelled: {worst}); "
            "they are masked out of the stage-1 loss, not treated as compliant", highlight=False, markup=False,
            soft_wrap=True)


def _check_prior_readable(prior_dir: Path, manifest: dict[str, Any]) -> None:
    """--resume reuses a finished prior only if it loads (a corrupt one: delete it, one line)."""
    from model.priors import Prior

    Prior.load(prior_dir, expected_data_hashes={"dataset_id": str(manifest.get("dataset_id"))})
