"""Two-stage training of the anchor classifiers (paper Sec. III-C/D, implementation appendix).

Stage 1 (rule prior): the network learns which anchors comply with the traffic rules, a
multi-label task with independent sigmoid BCE per anchor (`model.losses.rule_bce`).
- unified: one task whose label is the per-anchor AND of all rules of `stage1.rule_sets`;
- chained: one task per rule set, in order; task t starts from task t-1's weights and is
  regularised by its posterior (`PriorPenalty`, N = training-set size), and its GP precision
  starts at γ P_{t-1} (P_t = γ P_{t-1} + Σ φφᵀ).
The final task's posterior (β̃, Σ̃⁻¹, θ̃_NN) is saved as the `Prior` (OUT/prior/: prior.pt + prior.json).

Stage 2 (posterior): anchor NLL on the ground-truth anchor + the prior penalty
(λ_GP/N)·½·tr(Δβᵀ Σ̃⁻¹ Δβ) + (λ_NN/N)·½·‖θ_NN − θ̃_NN‖² (Eq. 3/5, quadratic, not the
reference's quartic form). The GP precision starts each epoch at γ_GP Σ̃⁻¹ (Eq. 4) and
accumulates Σ p(1−p) φφᵀ during the epoch, so the final epoch's precision is the posterior.
The network is initialised from the prior by default (`stage2.init_from_prior`; the reference
starts from random weights, `--from-scratch`).

Every stage run directory holds: `last.pt` (model, optimizer, RNG states, history; written
atomically each epoch), `best.pt` (min validation monitor), `metrics.json` / `metrics.csv`
(one row per epoch) and `done.json` when finished. `resume=True` continues from `last.pt`
with bit-identical results on CPU: the sampler order is a function of (seed, epoch) and the
torch/numpy/python RNG states, the optimizer state and the spectral-norm power-iteration vectors
(non-persistent buffers of `model.spectral_norm`, saved here as `sn`) are restored.

Devices: `run.device=auto` picks CUDA when visible; AMP (bf16, fp16 + GradScaler where bf16 is
missing) only on CUDA; losses and metrics are computed in float32. DDP: launched with
`torchrun --nproc_per_node N -m model.cli run ...`, every rank trains on its DistributedSampler
shard, DDP averages the gradients, the GP precision increments of the epoch are summed with
all_reduce (so the posterior precision holds every training sample once), and rank 0 validates,
checkpoints and decides early stopping (broadcast to all ranks). Tested on CPU with gloo and two
processes (tests/model/train/test_ddp.py).
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, DistributedSampler

from model.api import Batch, ModelOutput
from model.config import Config, StageConfig, config_hash, dump_toml
from model.runtime import (
    DistInfo,
    atomic_save,
    atomic_write_json,
    atomic_write_text,
    capture_rng,
    init_distributed,
    library_versions,
    resolve_device,
    restore_rng,
    seed_everything,
)

__all__ = [
    "FitResult",
    "StopTraining",
    "TrainingError",
    "run_full",
    "run_stage1",
    "run_stage2",
]


class TrainingError(RuntimeError):
    """Bad input to a training run (artifacts, prior, config); the message names the fix."""


class StopTraining(Exception):
    """Raised when the `stop_at` hook says so (tests simulate a kill with it)."""


# ----------------------------------------------------------------------------- context

@dataclass
class Context:
    cfg: Config
    device: torch.device
    dist: DistInfo
    amp_dtype: torch.dtype | None
    progress: bool

    @classmethod
    def create(cls, cfg: Config) -> Context:
        device = resolve_device(cfg.run.device)
        info = init_distributed(device)
        if device.type == "cuda":
            torch.cuda.set_device(device)
        if cfg.run.threads > 0:
            torch.set_num_threads(cfg.run.threads)
        amp = None
        if cfg.run.amp and device.type == "cuda":
            amp = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
        return cls(cfg, device, info, amp, cfg.run.progress and info.is_main)

    def autocast(self):
        if self.amp_dtype is None:
            return nullcontext()
        return torch.autocast(self.device.type, dtype=self.amp_dtype)

    def barrier(self) -> None:
        if self.dist.enabled:
            dist.barrier()


# ----------------------------------------------------------------------------- data

def open_artifacts(cfg: Config):
    """Validate the artifact dir (manifest, schema version, raster size) and return its manifest."""
    from model.data import read_manifest  # checks presence, JSON and the schema version

    root = Path(cfg.data.artifacts)
    if not cfg.data.artifacts or not root.is_dir():
        raise TrainingError(
            f"artifact directory {str(root)!r} does not exist; build one with "
            "`shift-label build` and pass it with --artifacts"
        )
    manifest = read_manifest(root)
    size = int(manifest.get("raster", {}).get("size_px", 0))
    if cfg.data.raster_px and size and size != cfg.data.raster_px:
        raise TrainingError(
            f"preset {cfg.preset!r} expects {cfg.data.raster_px} px rasters but {root} holds "
            f"{size} px; rebuild with the matching raster preset or pass --set data.raster_px=0"
        )
    return manifest


def make_dataset(cfg: Config, role: str, rule_names: list[str] | None = None, *, city: str = ""):
    from model.data import ArtifactDataset

    fraction = cfg.data.fraction if role == "train" else 1.0
    return ArtifactDataset(cfg.data.artifacts, role, rules=rule_names or None, city=city or None,
                           fraction=fraction, seed=cfg.run.seed)


def _as_batch(batch: Batch) -> Batch:
    """collate_fn: `ArtifactDataset.__getitems__` already returns a whole Batch."""
    return batch


def train_loader(ctx: Context, ds, batch_size: int) -> tuple[DataLoader, DistributedSampler]:
    """Shuffled loader whose order depends only on (seed, epoch): `sampler.set_epoch(e)`."""
    sampler = DistributedSampler(ds, num_replicas=ctx.dist.world_size, rank=ctx.dist.rank,
                                 shuffle=True, seed=ctx.cfg.run.seed, drop_last=False)
    drop_last = len(ds) // ctx.dist.world_size > batch_size  # a lone 1-sample batch breaks BN
    loader = DataLoader(ds, batch_size=batch_size, sampler=sampler, drop_last=drop_last,
                        num_workers=ctx.cfg.data.num_workers, collate_fn=_as_batch,
                        pin_memory=ctx.device.type == "cuda",
                        persistent_workers=ctx.cfg.data.num_workers > 0)
    return loader, sampler


def eval_loader(ctx: Context, ds) -> DataLoader:
    return DataLoader(ds, batch_size=ctx.cfg.data.eval_batch_size, shuffle=False,
                      num_workers=ctx.cfg.data.num_workers, collate_fn=_as_batch,
                      pin_memory=ctx.device.type == "cuda")


# ----------------------------------------------------------------------------- model

def build_model(cfg: Config, num_anchors: int, state_dim: int = 3) -> nn.Module:
    """The `AnchorClassifier` of `cfg.model` for K = num_anchors."""
    from model.network import AnchorClassifier

    m = cfg.model
    head_kwargs: dict[str, Any] = {}
    if m.head in ("sngp", "hetsngp"):
        head_kwargs.update(num_features=m.rff_dim, ridge=m.gp_ridge, amplitude=m.gp_amplitude)
    if m.head == "hetsngp":
        head_kwargs.update(num_factors=m.num_factors, train_mc_samples=m.train_mc_samples,
                           test_mc_samples=m.test_mc_samples, sngp_var_weight=m.w_sngp,
                           het_var_weight=m.w_het)
    return AnchorClassifier(m.backbone, hidden_dim=m.hidden_dim, head=m.head,
                            num_classes=num_anchors, sn_bound=m.spec_norm_bound,
                            state_dim=state_dim, head_kwargs=head_kwargs, state_norm=m.state_norm)


def unwrap(model: nn.Module) -> nn.Module:
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model


def head_of(model: nn.Module):
    return unwrap(model).head


def set_temperature(model: nn.Module, temperature: float) -> None:
    """τ of the (het)SNGP head; not part of the state dict, so set it whenever a model is built."""
    head = head_of(model)
    if hasattr(head, "temperature"):
        head.temperature = temperature


def gp_of(model: nn.Module):
    """The head's RandomFeatureGP, or None (softmax head)."""
    return head_of(model).gp


def sn_state(model: nn.Module) -> dict[str, Any]:
    """Power-iteration vectors of the spectral bound (non-persistent buffers of
    `model.spectral_norm`): a resumed run must continue from the same vectors to be identical."""
    from model.spectral_norm import bounded_layers

    return {name: (m.sn_u.clone(), m.sn_v.clone(), m._sn_input_shape)
            for name, m in bounded_layers(unwrap(model))}


def load_sn_state(model: nn.Module, state: dict[str, Any]) -> None:
    from model.spectral_norm import bounded_layers

    for name, m in bounded_layers(unwrap(model)):
        if name in state:
            u, v, shape = state[name]
            m.sn_u, m.sn_v, m._sn_input_shape = u.to(m.weight.device), v.to(m.weight.device), shape
            m._sn_version = m.weight._version  # the loaded weights are already projected


def _sync_precision(ctx: Context, model: nn.Module, start: torch.Tensor | None) -> None:
    """DDP: sum every rank's precision increment of this epoch (P = P_0 + Σ_ranks ΔP_r)."""
    if not ctx.dist.enabled or start is None:
        return
    gp = gp_of(model)
    delta = gp.precision - start
    dist.all_reduce(delta, op=dist.ReduceOp.SUM)
    dist.all_reduce(gp.n_accumulated, op=dist.ReduceOp.SUM)
    gp.precision.copy_(start + delta)
    gp._invalidate()


# ----------------------------------------------------------------------------- tasks

@dataclass
class Task:
    """What one training stage optimises and monitors."""

    name: str
    kind: str  # "multilabel" (stage 1) | "multiclass" (stage 2)
    rule_names: list[str] = field(default_factory=list)  # stage 1: rules ANDed into the label
    monitor: str = "NLL"  # validation key minimised (early stopping, best checkpoint)

    def target(self, batch: Batch) -> torch.Tensor:
        if self.kind == "multilabel":
            return batch.rule_labels.all(1).float()  # [B, K] AND over the task's rules
        return batch.gt_class

    def data_loss(self, out: ModelOutput, batch: Batch) -> torch.Tensor:
        from model.losses import anchor_nll, rule_bce

        if self.kind == "multilabel":
            return rule_bce(out, self.target(batch))
        return anchor_nll(out, batch.gt_class)


def evaluate_task(ctx: Context, model: nn.Module, task: Task, loader: DataLoader,
                  anchors: torch.Tensor) -> dict[str, float]:
    """Validation metrics: the stage-1 BCE (and accuracy) or the full stage-2 metric suite."""
    from model.metrics import MetricSuite

    model.eval()
    suite = MetricSuite(anchors) if task.kind == "multiclass" else None
    bce_sum, n = 0.0, 0
    with torch.no_grad():
        for batch in loader:
            batch = batch.to(ctx.device)
            with ctx.autocast():
                out = unwrap(model)(batch, task=task.kind)
            out = _float_output(out)
            if suite is not None:
                suite.update(out.probs, batch.future, batch.gt_class,
                             epistemic=out.epistemic, aleatoric=out.aleatoric)
            else:
                bce_sum += float(task.data_loss(out, batch)) * len(batch)
                n += len(batch)
    if suite is not None:
        return suite.compute()
    return {"rule_bce": bce_sum / max(n, 1)}


def _float_output(out: ModelOutput) -> ModelOutput:
    return ModelOutput(out.logits.float(), out.probs.float(), out.epistemic.float(),
                       out.aleatoric.float(), out.details)


# ----------------------------------------------------------------------------- fit loop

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


def fit(ctx: Context, model: nn.Module, task: Task, stage: StageConfig, batch_size: int,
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
    done = run_dir / "done.json"
    if resume and done.exists():  # finished earlier: load the selected model and return
        best = torch.load(run_dir / "best.pt", map_location=ctx.device, weights_only=False)
        unwrap(model).load_state_dict(best["model"])
        load_sn_state(model, best["sn"])
        info = json.loads(done.read_text())
        hist = json.loads((run_dir / "metrics.json").read_text())["epochs"]
        return FitResult(run_dir, info["best_epoch"], info["best_value"], hist, info["epochs"])

    model.to(ctx.device)
    opt = torch.optim.SGD(unwrap(model).parameters(), lr=stage.lr, momentum=stage.momentum)
    unwrap(model).attach_optimizer(opt)
    loader, sampler = train_loader(ctx, train_ds, batch_size)
    vloader = eval_loader(ctx, val_ds) if ctx.dist.is_main else None
    gp = gp_of(model)
    set_temperature(model, stage.temperature)

    history: list[dict[str, Any]] = []
    start_epoch, best_value, best_epoch, bad = 0, math.inf, -1, 0
    last = run_dir / "last.pt"
    resumed_from = 0
    if resume and last.exists():
        ck = torch.load(last, map_location=ctx.device, weights_only=False)
        unwrap(model).load_state_dict(ck["model"])
        load_sn_state(model, ck["sn"])
        opt.load_state_dict(ck["optimizer"])
        restore_rng(ck["rng"])
        history, best_value, best_epoch, bad = ck["history"], ck["best_value"], ck["best_epoch"], ck["bad"]
        start_epoch = resumed_from = ck["epoch"] + 1

    ddp_model = model
    if ctx.dist.enabled and not isinstance(model, nn.parallel.DistributedDataParallel):
        ddp_model = nn.parallel.DistributedDataParallel(
            model, device_ids=[ctx.device.index] if ctx.device.type == "cuda" else None)
    scaler = torch.amp.GradScaler(enabled=ctx.amp_dtype == torch.float16)

    for epoch in range(start_epoch, stage.epochs):
        if bad >= stage.patience:
            break
        t0 = time.perf_counter()
        sampler.set_epoch(epoch)
        ddp_model.train()
        p_start = None
        if gp is not None:  # fresh precision each epoch (the last epoch's is the posterior)
            gp.reset_precision()
            p_start = gp.precision.detach().clone()
        loss_sum, data_sum, n_seen = 0.0, 0.0, 0
        with _progress(ctx, len(loader), f"{label or task.name} ep {epoch + 1}/{stage.epochs}") as bar:
            for batch in loader:
                batch = batch.to(ctx.device, non_blocking=True)
                with ctx.autocast():
                    out = ddp_model(batch, task=task.kind)
                    data = task.data_loss(_float_output(out), batch)
                    loss = data + (penalty(unwrap(model)) if penalty is not None else 0.0)
                opt.zero_grad(set_to_none=True)
                scaler.scale(loss).backward()
                scaler.step(opt)
                scaler.update()
                b = len(batch)
                loss_sum += float(loss.detach()) * b
                data_sum += float(data.detach()) * b
                n_seen += b
                bar(loss=loss_sum / n_seen)
        _sync_precision(ctx, model, p_start)
        row: dict[str, Any] = {"epoch": epoch, "train_loss": loss_sum / max(n_seen, 1),
                               "train_data_loss": data_sum / max(n_seen, 1), "lr": stage.lr}
        if ctx.dist.is_main:
            val = evaluate_task(ctx, model, task, vloader, anchors)
            row.update({f"val_{k}": v for k, v in val.items()})
            row["time_s"] = time.perf_counter() - t0
            value = val[task.monitor]
            if value < best_value:  # NaN never improves
                best_value, best_epoch, bad = value, epoch, 0
                atomic_save({"model": unwrap(model).state_dict(), "sn": sn_state(model),
                             "epoch": epoch, "value": value}, run_dir / "best.pt")
            else:
                bad += 1
            history.append(row)
            atomic_save({"model": unwrap(model).state_dict(), "sn": sn_state(model),
                         "optimizer": opt.state_dict(),
                         "rng": capture_rng(), "epoch": epoch, "history": history,
                         "best_value": best_value, "best_epoch": best_epoch, "bad": bad}, last)
            _write_history(run_dir, history)
            if ctx.progress:
                _print_epoch(label or task.name, row, task.monitor)
        bad, best_epoch, best_value = _broadcast(ctx, bad, best_epoch, best_value)
        if stop_at is not None and stop_at(run_dir, epoch):
            raise StopTraining(f"stopped after epoch {epoch} of {run_dir}")

    if best_epoch < 0:
        raise TrainingError(f"{task.name}: no epoch produced a finite validation {task.monitor}")
    best = torch.load(run_dir / "best.pt", map_location=ctx.device, weights_only=False)
    unwrap(model).load_state_dict(best["model"])
    load_sn_state(model, best["sn"])
    if ctx.dist.is_main:
        atomic_write_json(done, {"best_epoch": best_epoch, "best_value": best_value,
                                 "epochs": len(history), "monitor": task.monitor})
    ctx.barrier()
    return FitResult(run_dir, best_epoch, best_value, history, resumed_from)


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
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
        )

        self._p = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                           TextColumn("loss {task.fields[loss]:.4f}"), TimeElapsedColumn(),
                           transient=True)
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


# ----------------------------------------------------------------------------- stages

#: Config fields that never change a run's outputs: where the artifacts live (their dataset id
#: stands in for them), how progress is shown, how many loader processes feed the batches.
_NOT_IDENTITY: tuple[tuple[str, str], ...] = (("data", "artifacts"), ("data", "num_workers"), ("run", "progress"))


def run_identity(cfg: Config, manifest: dict[str, Any]) -> dict[str, Any]:
    """What a stage-2 run's outputs depend on: the config (less `_NOT_IDENTITY`) and the
    artifacts' dataset id. Recorded in run.json; a finished run is reused only for the same."""
    d = cfg.to_dict()
    for section, key in _NOT_IDENTITY:
        d[section].pop(key, None)
    return json.loads(json.dumps({"dataset_id": manifest.get("dataset_id"), "config": d}, default=str))


def _flat(d: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out: dict[str, Any] = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def identity_mismatch(run_dir: Path, identity: dict[str, Any]) -> str:
    """'' when `run_dir` holds no run or a run recorded with `identity`; else what differs
    (up to three keys, "key: recorded -> now")."""
    meta_path = run_dir / "run.json"
    if not meta_path.exists():
        return ""
    try:
        recorded = json.loads(meta_path.read_text()).get("identity")
    except json.JSONDecodeError:
        return f"{meta_path} is not valid JSON"
    if recorded is None:
        return "run.json records no identity (written by an older version)"
    if recorded == identity:
        return ""
    old, new = _flat(recorded), _flat(identity)
    diff = [f"{k.removeprefix('config.')}: {old.get(k)!r} -> {new.get(k)!r}"
            for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]
    return "; ".join(diff[:3]) + (f"; +{len(diff) - 3} more" if len(diff) > 3 else "")


def check_resumable(run_dir: Path, identity: dict[str, Any]) -> None:
    """Raise TrainingError when `--resume` would continue (or reuse) a run of another identity."""
    why = identity_mismatch(run_dir, identity)
    if why:
        raise TrainingError(
            f"{run_dir} holds a run of another configuration ({why}); --resume only continues the same run: "
            "choose a new --out, or drop --resume to train there from scratch"
        )


def write_run_metadata(run_dir: Path, cfg: Config, manifest: dict[str, Any], extra: dict | None = None,
                       identity: dict[str, Any] | None = None) -> None:
    """config.json/.toml, seed, library versions, the artifact identity and the run identity
    (default :func:`run_identity`) beside the outputs."""
    import hashlib

    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(run_dir / "config.json", cfg.to_dict())
    atomic_write_text(run_dir / "config.toml", dump_toml(cfg))
    meta = {
        "seed": cfg.run.seed,
        "versions": library_versions(),
        "artifacts": {"path": cfg.data.artifacts, "dataset_id": manifest.get("dataset_id"),
                      "schema_version": manifest.get("schema_version"),
                      "manifest_sha256": hashlib.sha256(
                          (Path(cfg.data.artifacts) / "manifest.json").read_bytes()).hexdigest()},
        "config_hash": config_hash(cfg.to_dict()),
        "identity": identity if identity is not None else run_identity(cfg, manifest),
        **(extra or {}),
    }
    atomic_write_json(run_dir / "run.json", meta)


def stage1_tasks(cfg: Config, manifest: dict[str, Any]) -> list[Task]:
    rule_sets: dict[str, list[str]] = manifest.get("rule_sets", {})
    unknown = [s for s in cfg.stage1.rule_sets if s not in rule_sets]
    if unknown:
        raise TrainingError(
            f"stage1.rule_sets names {unknown} but the artifacts define {sorted(rule_sets)}; "
            "fix --set stage1.rule_sets=... or rebuild the labels"
        )
    groups = [[r for s in cfg.stage1.rule_sets for r in rule_sets[s]]] \
        if cfg.stage1.mode == "unified" else [list(rule_sets[s]) for s in cfg.stage1.rule_sets]
    names = ["+".join(cfg.stage1.rule_sets)] if cfg.stage1.mode == "unified" else list(cfg.stage1.rule_sets)
    return [Task(f"{cfg.stage1.mode}-{n}" if cfg.stage1.mode == "unified" else f"chained{i}-{n}",
                 "multilabel", g, monitor="rule_bce") for i, (n, g) in enumerate(zip(names, groups, strict=True))]


def stage1_identity(cfg: Config, manifest: dict[str, Any]) -> dict[str, Any]:
    """What a stage-1 prior depends on, nothing else (models that share it may differ in the rest)."""
    d = cfg.to_dict()
    relevant = {
        "dataset_id": manifest.get("dataset_id"),
        "seed": cfg.run.seed,
        "data": {k: d["data"][k] for k in ("train_city", "fraction", "batch_size")},
        "model": {**{k: v for k, v in d["model"].items() if k != "name"}, "head": cfg.model.head},
        "stage1": d["stage1"],
    }
    return json.loads(json.dumps(relevant, default=str))


def stage1_key(cfg: Config, manifest: dict[str, Any]) -> str:
    """Cache key of a stage-1 prior: a hash of :func:`stage1_identity`."""
    return config_hash(stage1_identity(cfg, manifest))


def run_stage1(cfg: Config, out_dir: Path, *, resume: bool = False,
               stop_at: StopHook | None = None) -> Path:
    """Train the rule prior; returns its directory OUT/prior (prior.pt + prior.json)."""
    from model.priors import Prior, PriorPenalty, init_from_prior

    ctx = Context.create(cfg)
    seed_everything(cfg.run.seed, cfg.run.deterministic)
    manifest = open_artifacts(cfg)
    tasks = stage1_tasks(cfg, manifest)
    prior_dir = out_dir / "prior"
    identity = stage1_identity(cfg, manifest)
    if resume:
        check_resumable(out_dir, identity)
        if (prior_dir / "prior.json").exists():
            return prior_dir
    if ctx.dist.is_main:
        write_run_metadata(out_dir, cfg, manifest, {"stage": 1, "tasks": [t.name for t in tasks]}, identity=identity)
    first = make_dataset(cfg, "val", tasks[0].rule_names, city=cfg.data.train_city)
    anchors = first.anchors
    model = build_model(cfg, anchors.shape[0]).to(ctx.device)
    prior = None
    hashes = {"dataset_id": str(manifest.get("dataset_id"))}
    for i, task in enumerate(tasks):
        train_ds = make_dataset(cfg, "train", task.rule_names, city=cfg.data.train_city)
        val_ds = make_dataset(cfg, "val", task.rule_names, city=cfg.data.train_city)
        penalty = None
        if prior is not None:  # chained: start from and regularise by the previous posterior
            init_from_prior(unwrap(model), prior, gamma_gp=cfg.stage1.gamma_gp)
            penalty = PriorPenalty(prior, n_train=len(train_ds), lambda_gp=cfg.stage1.lambda_gp,
                                   lambda_nn=cfg.stage1.lambda_nn).to(ctx.device)
        fit(ctx, model, task, cfg.stage1, cfg.batch_size("stage1"), train_ds, val_ds, anchors,
            out_dir / f"task{i}-{task.name}", penalty=penalty, resume=resume,
            stop_at=stop_at, label=f"stage1 {task.name}")
        prior = Prior.from_model(unwrap(model), tasks=[*(prior.tasks if prior else []), task.name],
                                 data_hashes=hashes, config=cfg.to_dict()["model"],
                                 meta={"rules": task.rule_names, "seed": cfg.run.seed})
    assert prior is not None
    if ctx.dist.is_main:
        prior.save(prior_dir)
    ctx.barrier()
    return prior_dir


def run_stage2(cfg: Config, out_dir: Path, prior_path: Path | None = None, *,
               resume: bool = False, stop_at: StopHook | None = None) -> FitResult:
    """Train the posterior on the ground-truth anchors (regularised by the prior if given)."""
    from model.priors import Prior, PriorPenalty, init_from_prior

    ctx = Context.create(cfg)
    seed_everything(cfg.run.seed + 1, cfg.run.deterministic)  # stage 2 draws its own streams
    manifest = open_artifacts(cfg)
    if resume:  # before run.json is rewritten: a finished run of another config is not "done"
        check_resumable(out_dir, run_identity(cfg, manifest))
    if cfg.model.uses_prior and prior_path is None:
        raise TrainingError(f"model {cfg.model.name} needs a stage-1 prior: pass --prior PRIOR.pt "
                            "or use `shift-train run`")
    train_ds = make_dataset(cfg, "train", city=cfg.data.train_city)
    val_ds = make_dataset(cfg, "val", city=cfg.data.train_city)
    anchors = train_ds.anchors
    model = build_model(cfg, anchors.shape[0]).to(ctx.device)
    penalty = None
    prior_info: dict[str, Any] = {}
    if prior_path is not None:
        prior = Prior.load(prior_path, expected_data_hashes={"dataset_id": str(manifest.get("dataset_id"))})
        if model_cfg_mismatch(prior, cfg):
            raise TrainingError(f"prior {prior_path} was trained with another model config "
                                f"({model_cfg_mismatch(prior, cfg)}); re-run stage 1 with this preset")
        # RFF copied always, precision starts at γ Σ̃⁻¹; weights from the prior unless from scratch
        init_from_prior(unwrap(model), prior, gamma_gp=cfg.stage2.gamma_gp,
                        init_weights=cfg.stage2.init_from_prior)
        penalty = PriorPenalty(prior, n_train=len(train_ds), lambda_gp=cfg.stage2.lambda_gp,
                               lambda_nn=cfg.stage2.lambda_nn).to(ctx.device)
        prior_info = {"prior": str(prior_path), "prior_tasks": prior.tasks}
    if ctx.dist.is_main:
        write_run_metadata(out_dir, cfg, manifest, {"stage": 2, "n_train": len(train_ds), **prior_info})
    stage = cfg.stage2
    lr = stage.resolved_lr(cfg.data.fraction)
    stage_cfg = type(stage)(**{**stage.__dict__, "lr": lr})
    return fit(ctx, model, Task("posterior", "multiclass", monitor="NLL"), stage_cfg,
               cfg.batch_size("stage2"), train_ds, val_ds, anchors, out_dir / "stage2",
               penalty=penalty, resume=resume,
               stop_at=stop_at, label=f"stage2 {cfg.model.name}")


def model_cfg_mismatch(prior, cfg: Config) -> str:
    """'' if the prior's architecture matches cfg.model, else the first differing key."""
    want = cfg.to_dict()["model"]
    for key in ("backbone", "hidden_dim", "rff_dim", "num_factors", "gp_amplitude", "state_norm"):
        if key in prior.config and prior.config[key] != want[key]:
            return f"model.{key}: prior {prior.config[key]!r}, now {want[key]!r}"
    return ""


def run_full(cfg: Config, out_dir: Path, *, resume: bool = False, prior_cache: Path | None = None,
             stop_at: StopHook | None = None) -> tuple[FitResult, Path | None]:
    """Stage 1 (if the model uses a prior; cached by `stage1_key` under prior_cache) + stage 2."""
    prior_path = None
    if cfg.model.uses_prior:
        manifest = open_artifacts(cfg)
        s1_dir = (prior_cache / stage1_key(cfg, manifest)) if prior_cache else out_dir / "stage1"
        prior_path = run_stage1(cfg, s1_dir, resume=resume or prior_cache is not None,
                                stop_at=stop_at)
    return run_stage2(cfg, out_dir, prior_path, resume=resume,
                      stop_at=stop_at), prior_path


def load_trained(cfg: Config, run_dir: Path, device: torch.device, num_anchors: int) -> nn.Module:
    """The selected (best) stage-2 model of a run directory."""
    model = build_model(cfg, num_anchors)
    ck = run_dir / "stage2" / "best.pt"
    if not ck.exists():
        raise TrainingError(f"{run_dir} holds no trained model ({ck} missing); run `shift-train run` first")
    state = torch.load(ck, map_location="cpu", weights_only=False)
    model.load_state_dict(state["model"])
    set_temperature(model, cfg.stage2.temperature)
    model.to(device)
    load_sn_state(model, state["sn"])
    return model.eval()
