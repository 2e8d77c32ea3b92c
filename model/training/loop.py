"""The training loop of one stage (:func:`fit`): epochs of SGD with checkpoints, early stopping,
resume, progress and the optional TensorBoard curves.

Every stage run directory holds ``last.pt`` (model, optimizer, RNG states, history; written
atomically each epoch: temp file, fsync, rename), ``best.pt`` (min validation monitor),
``metrics.json`` / ``metrics.csv`` (one row per epoch) and ``done.json`` when finished; with
``run.tensorboard`` also each row as scalars under ``tensorboard/`` (``model.curves.CurveLogger``).
Faults are one line: a corrupt checkpoint on resume (``model.checkpoint.load_checkpoint``: the
file and the fix), a failed write (``model.runtime.WriteError``: the previous file is intact),
Ctrl-C (:class:`~model.training.errors.TrainingInterrupted`: what was kept, resume with
--resume). ``resume=True`` continues from ``last.pt`` with bit-identical results on CPU: the
sampler order is a function of (seed, epoch), and the torch/numpy/python RNG states, the
optimizer state and the spectral-norm power-iteration vectors (non-persistent buffers of
``model.spectral_norm``, saved as ``sn``) are restored.

GP heads: the precision starts afresh every epoch (``reset_precision``) and accumulates over
the epoch; it is a persistent buffer, so ``best.pt`` holds the selected (best) epoch's, and that
precision (reloaded at the end) is the posterior. DDP: DDP averages the gradients, the
GP precision increments of the epoch are summed over the ranks with ``all_reduce`` (so the
posterior precision holds every training sample once), and rank 0 validates, checkpoints and
decides early stopping (broadcast to all ranks). Tested on CPU with gloo and two processes
(tests/model/training/test_ddp.py).
"""

from __future__ import annotations

import csv
import io
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from model.builders import build_optimizer, set_temperature
from model.checkpoint import (
    checkpoint_meta,
    load_checkpoint,
    load_weights,
    read_run_json,
    remove_stale_temps,
    stage_fix,
)
from model.config import StageConfig
from model.curves import CurveLogger
from model.runtime import (
    atomic_save,
    atomic_write_json,
    atomic_write_text,
    capture_rng,
    first_line,
    restore_rng,
)
from model.spectral_norm import power_iteration_state
from model.training.context import Context, eval_loader, gp_of, train_loader, unwrap
from model.training.errors import StopTraining, TrainingError, TrainingInterrupted
from model.training.tasks import StageTask, evaluate_task, float_output

__all__ = ["FitResult", "Penalty", "StopHook", "fit"]


@dataclass
class FitResult:
    run_dir: Path
    best_epoch: int
    best_value: float
    history: list[dict[str, Any]]
    resumed_from: int = 0


Penalty = Callable[[nn.Module], torch.Tensor]
StopHook = Callable[[Path, int], bool]  # (stage run dir, epoch) -> stop now (simulated kill)


def _write_history(run_dir: Path, history: list[dict[str, Any]]) -> None:
    atomic_write_json(run_dir / "metrics.json", {"epochs": history})
    keys: list[str] = []
    for row in history:
        keys += [k for k in row if k not in keys]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    w.writerows(history)
    atomic_write_text(run_dir / "metrics.csv", buf.getvalue())


def fit(ctx: Context, model: nn.Module, task: StageTask, stage: StageConfig, batch_size: int,
        train_ds, val_ds, anchors: torch.Tensor, run_dir: Path, *,
        penalty: Penalty | None = None,
        resume: bool = False, stop_at: StopHook | None = None,
        label: str = "") -> FitResult:
    """Train `model` on `task` with SGD(momentum), checkpointing every epoch.

    Early stopping: stop when `task.monitor` on the validation set has not improved for
    `stage.patience` epochs; the best epoch's weights (and its GP precision) are restored at the
    end, so the returned model is the selected one.
    """
    run_dir.mkdir(parents=True, exist_ok=True)
    if ctx.dist.is_main:
        remove_stale_temps(run_dir)
    done = run_dir / "done.json"
    if resume and done.exists():  # finished earlier: load the selected model and return
        info = read_run_json(done, run_dir)
        metrics = read_run_json(run_dir / "metrics.json", run_dir)
        try:
            hist = metrics["epochs"]
            result = FitResult(run_dir, info["best_epoch"], info["best_value"], hist, info["epochs"])
        except (KeyError, TypeError) as e:
            raise TrainingError(f"{done} or {run_dir / 'metrics.json'} lacks {e}; {stage_fix(run_dir)}") from None
        best_path = run_dir / "best.pt"
        load_weights(model, load_checkpoint(best_path, ctx.device), best_path)
        return result

    model.to(ctx.device)
    meta = checkpoint_meta(ctx.cfg, anchors, task.name)  # the checkpoints describe themselves
    opt = build_optimizer(model, stage)
    loader, sampler = train_loader(ctx, train_ds, batch_size)
    vloader = eval_loader(ctx, val_ds) if ctx.dist.is_main else None
    gp = gp_of(model)
    set_temperature(model, stage.temperature)

    history: list[dict[str, Any]] = []
    start_epoch, best_value, best_epoch, bad = 0, math.inf, -1, 0
    last = run_dir / "last.pt"
    resumed_from = 0
    if resume and last.exists():
        ck = load_checkpoint(last, ctx.device, ("model", "sn", "optimizer", "rng", "epoch", "history",
                                                "best_value", "best_epoch", "bad"))
        load_weights(model, ck, last)
        try:
            opt.load_state_dict(ck["optimizer"])
            restore_rng(ck["rng"])
        except (RuntimeError, KeyError, ValueError, TypeError) as e:
            raise TrainingError(f"{last} holds an optimizer/RNG state that does not fit ({first_line(e)}); "
                                f"{stage_fix(run_dir)}") from None
        history, best_value, best_epoch, bad = ck["history"], ck["best_value"], ck["best_epoch"], ck["bad"]
        start_epoch = resumed_from = ck["epoch"] + 1

    ddp_model = model
    if ctx.dist.enabled and not isinstance(model, nn.parallel.DistributedDataParallel):
        ddp_model = nn.parallel.DistributedDataParallel(
            model, device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None)
    scaler = torch.amp.GradScaler(enabled=ctx.amp_dtype == torch.float16)

    kept = start_epoch  # epochs whose state last.pt holds
    curves = CurveLogger(run_dir, ctx.cfg.run.tensorboard and ctx.dist.is_main, start_epoch)
    try:
        for epoch in range(start_epoch, stage.epochs):
            if bad >= stage.patience:
                break
            t0 = time.perf_counter()
            sampler.set_epoch(epoch)
            ddp_model.train()
            p_start = None
            if gp is not None:  # fresh precision each epoch (the selected epoch's is the posterior)
                gp.reset_precision()
                p_start = gp.precision.detach().clone()
            loss_sum, data_sum, n_seen, n_labelled = 0.0, 0.0, 0, 0
            with _progress(ctx, len(loader), f"{label or task.name} ep {epoch + 1}/{stage.epochs}") as bar:
                for batch in loader:
                    batch = batch.to(ctx.device, non_blocking=True)
                    with ctx.autocast():
                        out = ddp_model(batch, task=task.kind)
                        data = task.data_loss(float_output(out), batch)
                        loss = data + (penalty(unwrap(model)) if penalty is not None else 0.0)
                    opt.zero_grad(set_to_none=True)
                    scaler.scale(loss).backward()
                    scaler.step(opt)
                    scaler.update()
                    b = len(batch)
                    n_lab = int(task.labelled(batch).sum()) if task.kind == "multilabel" else b
                    loss_sum += float(loss.detach()) * b
                    data_sum += float(data.detach()) * n_lab
                    n_seen += b
                    n_labelled += n_lab
                    bar(loss=loss_sum / n_seen)
            _sync_precision(ctx, model, p_start)
            row: dict[str, Any] = {"epoch": epoch, "train_loss": loss_sum / max(n_seen, 1),
                                   "train_data_loss": data_sum / max(n_labelled, 1), "lr": stage.lr}
            if ctx.dist.is_main:
                val = evaluate_task(ctx, model, task, vloader, anchors)
                row.update({f"val_{k}": v for k, v in val.items()})
                row["time_s"] = time.perf_counter() - t0
                value = val[task.monitor]
                if value < best_value:  # NaN never improves
                    best_value, best_epoch, bad = value, epoch, 0
                    atomic_save({"model": unwrap(model).state_dict(), "sn": power_iteration_state(unwrap(model)),
                                 "epoch": epoch, "value": value, "meta": meta}, run_dir / "best.pt")
                else:
                    bad += 1
                history.append(row)
                curves.log(row)
                atomic_save({"model": unwrap(model).state_dict(), "sn": power_iteration_state(unwrap(model)),
                             "optimizer": opt.state_dict(),
                             "rng": capture_rng(), "epoch": epoch, "history": history,
                             "best_value": best_value, "best_epoch": best_epoch, "bad": bad,
                             "meta": meta}, last)
                kept = epoch + 1
                _write_history(run_dir, history)
                if ctx.progress:
                    _print_epoch(label or task.name, row, task.monitor)
            bad, best_epoch, best_value = _broadcast(ctx, bad, best_epoch, best_value)
            if stop_at is not None and stop_at(run_dir, epoch):
                raise StopTraining(f"stopped after epoch {epoch} of {run_dir}")
    except KeyboardInterrupt:
        raise TrainingInterrupted(_interrupted(label or task.name, last, kept, stage.epochs, run_dir)) from None
    finally:
        curves.close()

    if best_epoch < 0:
        raise TrainingError(f"{task.name}: no epoch produced a finite validation {task.monitor}")
    best_path = run_dir / "best.pt"
    load_weights(model, load_checkpoint(best_path, ctx.device), best_path)
    if ctx.dist.is_main:
        atomic_write_json(done, {"best_epoch": best_epoch, "best_value": best_value,
                                 "epochs": len(history), "monitor": task.monitor})
    ctx.barrier()
    return FitResult(run_dir, best_epoch, best_value, history, resumed_from)


def _interrupted(where: str, last: Path, kept: int, epochs: int, run_dir: Path) -> str:
    if kept:
        return (f"{where}: kept {last} with {kept} of {epochs} epoch(s) (the epoch in progress is lost); "
                "re-run the same command with --resume to continue from there")
    return (f"{where}: no epoch had finished, so nothing of this stage was kept (finished stages under "
            f"{run_dir.parent} are); re-run the same command with --resume to continue")


def _sync_precision(ctx: Context, model: nn.Module, start: torch.Tensor | None) -> None:
    """DDP: sum every rank's precision increment of this epoch (P = P_0 + Σ_ranks ΔP_r)."""
    if not ctx.dist.enabled or start is None:
        return
    gp = gp_of(model)
    delta = gp.precision - start
    dist.all_reduce(delta, op=dist.ReduceOp.SUM)
    dist.all_reduce(gp.n_accumulated, op=dist.ReduceOp.SUM)
    gp.assign_precision(start + delta)


def _broadcast(ctx: Context, bad: int, best_epoch: int, best_value: float) -> tuple[int, int, float]:
    """Rank 0 decides early stopping; every rank learns its decision (also a barrier)."""
    if not ctx.dist.enabled:
        return bad, best_epoch, best_value
    t = torch.tensor([bad, best_epoch, best_value], dtype=torch.float64, device=ctx.device)
    dist.broadcast(t, 0)
    return int(t[0].item()), int(t[1].item()), float(t[2].item())


class _progress:
    """A rich progress bar over batches showing the running loss (silent when disabled)."""

    def __init__(self, ctx: Context, total: int, desc: str):
        self.enabled, self.total, self.desc = ctx.progress, total, desc

    def __enter__(self):
        if not self.enabled:
            return lambda **kw: None
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
        )

        self._p = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                           TextColumn("loss {task.fields[loss]:.4f}"), TimeElapsedColumn(),
                           transient=True, console=Console(stderr=True))  # stdout: results only
        self._p.__enter__()
        self._t = self._p.add_task(self.desc, total=self.total, loss=float("nan"))

        def step(**fields):
            self._p.update(self._t, advance=1, **fields)

        return step

    def __exit__(self, *exc):
        if self.enabled:
            self._p.__exit__(*exc)
        return False


def _print_epoch(label: str, row: dict[str, Any], monitor: str) -> None:
    from rich.console import Console

    shown = {k: row[k] for k in ("train_loss", f"val_{monitor}", "val_minADE_1", "val_ECE",
                                 "val_RNK") if k in row}
    text = "  ".join(f"{k}={v:.4g}" for k, v in shown.items())
    Console(stderr=True).print(f"[bold]{label}[/] epoch {row['epoch'] + 1}: {text} ({row['time_s']:.1f}s)")
