"""Two-stage training of the anchor classifiers (paper Sec. III-C/D, implementation appendix).

Stage 1 (rule prior): the network learns which anchors comply with the traffic rules, a
multi-label task with independent sigmoid BCE per anchor (`model.losses.rule_bce`). A sample
without a label for some rule of the task (that rule raised during labelling) is masked out of
the loss and of the validation BCE, never taken as compliant (`Task.labelled`).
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
atomically each epoch: temp file, fsync, rename), `best.pt` (min validation monitor),
`metrics.json` / `metrics.csv` (one row per epoch) and `done.json` when finished. Faults are one
line: a corrupt checkpoint on resume (`load_checkpoint`: the file and "delete it"), a failed
write (`model.runtime.WriteError`: the previous file is intact), Ctrl-C (`TrainingInterrupted`:
what was kept, resume with --resume); numeric settings are range-checked first (`check_ranges`). `resume=True` continues from `last.pt`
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

import contextlib
import csv
import io
import json
import math
import os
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
from model.checkpoint import checkpoint_meta
from model.config import MAX_SEED, Config, ConfigError, StageConfig, config_hash, dump_toml
from model.curves import CurveLogger
from model.curves import check_available as check_curves_available
from model.runtime import (
    DistInfo,
    atomic_save,
    atomic_write_json,
    atomic_write_text,
    capture_rng,
    first_line,
    init_distributed,
    library_versions,
    os_reason,
    resolve_device,
    restore_rng,
    seed_everything,
)

__all__ = [
    "FitResult",
    "StopTraining",
    "TrainingError",
    "TrainingInterrupted",
    "check_out_dir",
    "check_ranges",
    "load_checkpoint",
    "run_full",
    "run_stage1",
    "run_stage2",
]


class TrainingError(RuntimeError):
    """Bad input to a training run (artifacts, prior, config); the message names the fix."""


class StopTraining(Exception):
    """Raised when the `stop_at` hook says so (tests simulate a kill with it)."""


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C during training; the message says what was kept and how to resume."""


#: The task name of stage 2 (what its checkpoints' ``meta.task`` says).
POSTERIOR_TASK = "posterior"


# ----------------------------------------------------------------------------- input checks

def _bad(key: str, want: str, value: Any) -> ConfigError:
    return ConfigError(f"{key} must be {want}, got {value!r}: fix the preset or the --set {key}=... override")


#: The largest value of any other integer setting (torch takes them as C ints).
MAX_INT = 2**31 - 1
#: Where a registry or a fixed vocabulary names the valid values (checked beside the ranges).
_ROLES = ("train", "val", "test")

#: (section, key) -> (test, what it must be). Integers are checked as ints, floats must be finite.
_RANGES: dict[tuple[str, str], tuple[Callable[[Any], bool], str]] = {
    ("run", "seed"): (lambda v: 0 <= v <= MAX_SEED, f"in [0, {MAX_SEED}] (2**32 - 1)"),
    ("run", "threads"): (lambda v: v >= 0, ">= 0 (0 = torch's default)"),
    ("data", "fraction"): (lambda v: 0.0 < v <= 1.0, "in (0, 1]"),
    ("data", "batch_size"): (lambda v: v >= 1, ">= 1"),
    ("data", "eval_batch_size"): (lambda v: v >= 1, ">= 1"),
    ("data", "num_workers"): (lambda v: v >= 0, ">= 0"),
    ("data", "raster_px"): (lambda v: v >= 0, ">= 0 (0 = accept the artifacts' size)"),
    ("model", "hidden_dim"): (lambda v: v >= 1, ">= 1"),
    ("model", "rff_dim"): (lambda v: v >= 1, ">= 1"),
    ("model", "num_factors"): (lambda v: v >= 1, ">= 1"),
    ("model", "spec_norm_bound"): (lambda v: v > 0, "> 0"),
    ("model", "train_mc_samples"): (lambda v: v >= 1, ">= 1"),
    ("model", "test_mc_samples"): (lambda v: v >= 1, ">= 1"),
    ("model", "w_sngp"): (lambda v: v >= 0, ">= 0"),
    ("model", "w_het"): (lambda v: v >= 0, ">= 0"),
    ("model", "gp_ridge"): (lambda v: v > 0, "> 0"),
    ("model", "gp_amplitude"): (lambda v: v > 0, "> 0"),
    ("eval", "n_qualitative"): (lambda v: v >= 0, ">= 0"),
    ("eval", "top_anchors"): (lambda v: v >= 1, ">= 1"),
}
_STAGE_RANGES: dict[str, tuple[Callable[[Any], bool], str]] = {
    "epochs": (lambda v: v >= 1, ">= 1"),
    "lr": (lambda v: v > 0, "> 0"),
    "momentum": (lambda v: 0 <= v < 1, "in [0, 1)"),
    "batch_size": (lambda v: v >= 0, ">= 0 (0 = data.batch_size)"),
    "patience": (lambda v: v >= 1, ">= 1"),
    "temperature": (lambda v: v > 0, "> 0"),
    "lambda_gp": (lambda v: v >= 0, ">= 0"),
    "lambda_nn": (lambda v: v >= 0, ">= 0"),
    "gamma_gp": (lambda v: v > 0, "> 0"),
}


def check_ranges(cfg: Config) -> Config:
    """Every numeric setting in its valid range (negative epochs, batch size 0, lr <= 0, NaN...):
    a :class:`model.config.ConfigError` naming the key, the range and the fix."""
    checks = [((sec, key), test, want) for (sec, key), (test, want) in _RANGES.items()]
    for stage in ("stage1", "stage2"):
        for key, (test, want) in _STAGE_RANGES.items():
            if stage == "stage2" and key == "lr":  # 0 = pick from stage2.lr_by_fraction
                test, want = (lambda v: v >= 0), ">= 0 (0 = from stage2.lr_by_fraction)"
            checks.append(((stage, key), test, want))
    for (sec, key), test, want in checks:
        obj = getattr(cfg, sec)
        if not hasattr(obj, key):
            continue
        v = getattr(obj, key)
        if isinstance(v, float) and not math.isfinite(v) or not test(v):
            raise _bad(f"{sec}.{key}", want, v)
    for sec in ("run", "data", "model", "stage1", "stage2", "eval"):  # huge integers: C int overflows
        for key, v in vars(getattr(cfg, sec)).items():
            if isinstance(v, int) and not isinstance(v, bool) and (sec, key) != ("run", "seed") and abs(v) > MAX_INT:
                raise _bad(f"{sec}.{key}", f"at most {MAX_INT} (2**31 - 1)", v)
    for stage in ("stage1", "stage2"):  # BatchNorm cannot train on a batch of one sample
        if stage == "stage1" and not cfg.model.uses_prior:
            continue
        if cfg.batch_size(stage) == 1:
            key = f"{stage}.batch_size" if getattr(cfg, stage).batch_size > 0 else "data.batch_size"
            raise _bad(key, ">= 2 (BatchNorm cannot train on a batch of one sample)", 1)
    if cfg.run.tensorboard:
        check_curves_available()
    from model.backbones import list_backbones  # a registry: the names registered

    if cfg.model.backbone not in list_backbones():
        raise _bad("model.backbone", f"one of {', '.join(list_backbones())}", cfg.model.backbone)
    if cfg.eval.role not in _ROLES:
        raise _bad("eval.role", f"one of {', '.join(_ROLES)}", cfg.eval.role)
    for frac, lr in cfg.stage2.lr_by_fraction.items():
        try:
            ok = 0.0 < float(frac) <= 1.0
        except ValueError:
            ok = False
        if not ok:
            raise _bad("stage2.lr_by_fraction", "keyed by fractions in (0, 1]", frac)
        if not (math.isfinite(lr) and lr > 0):
            raise _bad(f"stage2.lr_by_fraction.{frac}", "> 0", lr)
    return cfg


def check_train_size(cfg: Config) -> int:
    """The number of training samples (the train role of ``cfg.data.train_city``, after
    ``data.fraction``, as :func:`make_dataset` selects them); fewer than 2 per process is one
    :class:`TrainingError` line (BatchNorm cannot train on one sample), before anything is written."""
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from model.data.schema import SAMPLES_NAME

    path = Path(cfg.data.artifacts) / SAMPLES_NAME
    t = pq.read_table(path, columns=["role", "city", "location"])
    mask = pc.equal(t["role"], "train")
    city = cfg.data.train_city
    if city:
        mask = pc.and_(mask, pc.or_(pc.equal(t["city"], city), pc.equal(t["location"], city)))
    total = int(pc.sum(mask).as_py() or 0)
    n = max(1, int(round(cfg.data.fraction * total))) if total and cfg.data.fraction < 1.0 else total
    world = max(1, int(os.environ.get("WORLD_SIZE", "1") or 1))
    if total and -(-n // world) < 2:
        where = f"train samples{f' in {city}' if city else ''} of {path.parent}"
        raise TrainingError(
            f"data.fraction={cfg.data.fraction} leaves {n} of the {total} {where}"
            f"{f' ({world} processes)' if world > 1 else ''}: training needs at least 2 per process "
            "(BatchNorm); raise data.fraction or build a larger dataset")
    return n


def check_out_dir(path: Path) -> None:
    """--out must be (or become) a writable folder: one line naming the problem otherwise."""
    import tempfile

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise TrainingError(f"--out {path} exists and is not a folder: pass a folder path (it is created if missing)")
    blocker = next((q for q in path.parents if q.exists() and not q.is_dir()), None)
    if blocker is not None:
        raise TrainingError(f"--out {path}: {blocker} is a file, not a folder: pass a folder path")
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-probe.", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise TrainingError(f"--out {path} is not writable ({os_reason(e)}): choose a writable folder") from None


def _stage_fix(run_dir: Path) -> str:
    return (f"delete {run_dir} and re-run with --resume to retrain that stage from scratch (the other stages "
            "are kept), or start fresh with another --out")


def load_checkpoint(path: Path, device: torch.device | str, keys: tuple[str, ...] = ("model", "sn")) -> dict[str, Any]:
    """torch.load a checkpoint of this trainer; a missing, corrupt or truncated file (or one of
    another format) is one :class:`TrainingError` line: the file, the problem and the fix."""
    run_dir = path.parent
    if not path.is_file():
        raise TrainingError(f"{path} is missing although the stage is recorded as started; {_stage_fix(run_dir)}")
    try:
        ck = torch.load(path, map_location=device, weights_only=False)
    except Exception as e:  # noqa: BLE001 - zip, pickle, EOF, IO: all mean an unusable file
        raise TrainingError(f"{path} is corrupt or truncated ({type(e).__name__}: {first_line(e)}); "
                            f"{_stage_fix(run_dir)}") from None
    missing = [k for k in keys if not isinstance(ck, dict) or k not in ck]
    if missing:
        raise TrainingError(f"{path} is not a checkpoint of this trainer (it lacks {missing}); {_stage_fix(run_dir)}")
    return ck


def _load_weights(model: nn.Module, ck: dict[str, Any], path: Path) -> None:
    try:
        unwrap(model).load_state_dict(ck["model"])
        load_sn_state(model, ck["sn"])
    except (RuntimeError, KeyError, ValueError, TypeError) as e:
        raise TrainingError(f"{path} holds weights that do not fit this model ({first_line(e)}); "
                            f"{_stage_fix(path.parent)}") from None


def _read_json(path: Path, run_dir: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise TrainingError(f"{path} cannot be read ({type(e).__name__}: {first_line(e)}); "
                            f"{_stage_fix(run_dir)}") from None


def _remove_stale_temps(run_dir: Path) -> None:
    """Temp files of writes that a kill -9 interrupted (`.<name>.<rand>.tmp`): never complete."""
    for tmp in run_dir.glob(".*.tmp"):
        with contextlib.suppress(OSError):
            tmp.unlink()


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
    """Validate the artifact dir (manifest, schema version, the whole contract of ARTIFACTS.md via
    `model.data.validate`, raster size vs the preset) and return its manifest."""
    from model.data import read_manifest, validate_artifacts  # presence, JSON, schema version

    root = Path(cfg.data.artifacts)
    if not cfg.data.artifacts or not root.is_dir():
        raise TrainingError(
            f"artifact directory {str(root)!r} does not exist; build one with "
            "`shift-label build` and pass it with --artifacts"
        )
    manifest = read_manifest(root)
    validate_artifacts(root, manifest)  # before anything is written: one line naming the file and the fix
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
    per_rank = len(sampler)  # this rank's share (the sampler pads it to ceil(N / world_size))
    if per_rank < 2:
        raise TrainingError(f"{len(ds)} training sample(s) ({per_rank} per process): training needs at least 2 "
                            "(BatchNorm); raise data.fraction or build a larger dataset")
    # a lone 1-sample batch breaks BN: with more samples than a batch the partial last batch is
    # dropped; with fewer, the one batch holds them all (>= 2)
    drop_last = per_rank > batch_size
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

    def labelled(self, batch: Batch) -> torch.Tensor:
        """[B] bool: the sample has a label for every rule of the task (stage 1), so its AND
        label is known. A missing label is missing, not compliant: such samples are masked out
        of the stage-1 loss and of the validation BCE (a partial AND would only keep the
        anchors some other rule forbids, a biased label)."""
        if self.kind != "multilabel" or batch.rule_mask is None:
            return torch.ones(len(batch), dtype=torch.bool, device=batch.gt_class.device)
        return batch.rule_mask.all(1)

    def data_loss(self, out: ModelOutput, batch: Batch, reduction: str = "mean") -> torch.Tensor:
        """Stage 1: the Bernoulli NLL averaged over the labelled samples only (0 for a batch
        without any); stage 2: the anchor NLL."""
        from model.losses import anchor_nll, rule_bce

        if self.kind == "multilabel":
            return rule_bce(out, self.target(batch), mask=self.labelled(batch), reduction=reduction)
        return anchor_nll(out, batch.gt_class, reduction=reduction)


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
            else:  # masked: only samples labelled for every rule of the task count
                bce_sum += float(task.data_loss(out, batch, reduction="sum"))
                n += int(task.labelled(batch).sum())
    if suite is not None:
        return suite.compute()
    return {"rule_bce": bce_sum / n if n else math.nan, "n_labelled": float(n)}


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
    if ctx.dist.is_main:
        _remove_stale_temps(run_dir)
    done = run_dir / "done.json"
    if resume and done.exists():  # finished earlier: load the selected model and return
        info = _read_json(done, run_dir)
        metrics = _read_json(run_dir / "metrics.json", run_dir)
        try:
            hist = metrics["epochs"]
            result = FitResult(run_dir, info["best_epoch"], info["best_value"], hist, info["epochs"])
        except (KeyError, TypeError) as e:
            raise TrainingError(f"{done} or {run_dir / 'metrics.json'} lacks {e}; {_stage_fix(run_dir)}") from None
        best_path = run_dir / "best.pt"
        _load_weights(model, load_checkpoint(best_path, ctx.device), best_path)
        return result

    model.to(ctx.device)
    meta = checkpoint_meta(ctx.cfg, anchors, task.name)  # the checkpoints describe themselves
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
        ck = load_checkpoint(last, ctx.device, ("model", "sn", "optimizer", "rng", "epoch", "history",
                                                "best_value", "best_epoch", "bad"))
        _load_weights(model, ck, last)
        try:
            opt.load_state_dict(ck["optimizer"])
            restore_rng(ck["rng"])
        except (RuntimeError, KeyError, ValueError, TypeError) as e:
            raise TrainingError(f"{last} holds an optimizer/RNG state that does not fit ({first_line(e)}); "
                                f"{_stage_fix(run_dir)}") from None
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
            if gp is not None:  # fresh precision each epoch (the last epoch's is the posterior)
                gp.reset_precision()
                p_start = gp.precision.detach().clone()
            loss_sum, data_sum, n_seen, n_labelled = 0.0, 0.0, 0, 0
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
                    atomic_save({"model": unwrap(model).state_dict(), "sn": sn_state(model),
                                 "epoch": epoch, "value": value, "meta": meta}, run_dir / "best.pt")
                else:
                    bad += 1
                history.append(row)
                curves.log(row)
                atomic_save({"model": unwrap(model).state_dict(), "sn": sn_state(model),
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
    _load_weights(model, load_checkpoint(best_path, ctx.device), best_path)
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


# ----------------------------------------------------------------------------- stages

#: Config fields that never change a run's outputs: where the artifacts live (their dataset id
#: stands in for them), how progress is shown, how many loader processes feed the batches.
_NOT_IDENTITY: tuple[tuple[str, str], ...] = (("data", "artifacts"), ("data", "num_workers"), ("run", "progress"),
                                               ("run", "tensorboard"))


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
            f"choose another --out, or delete {run_dir} to train there from scratch"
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

    check_ranges(cfg)
    ctx = Context.create(cfg)
    seed_everything(cfg.run.seed, cfg.run.deterministic)
    manifest = open_artifacts(cfg)
    check_train_size(cfg)
    tasks = stage1_tasks(cfg, manifest)  # (an unknown rule set: refused before --out is created)
    check_out_dir(out_dir)
    prior_dir = out_dir / "prior"
    identity = stage1_identity(cfg, manifest)
    if resume:
        check_resumable(out_dir, identity)
        if (prior_dir / "prior.json").exists():
            _check_prior_readable(prior_dir, manifest)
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
        for ds in (train_ds, val_ds):
            _check_labelled(ctx, task, ds)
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


def _check_labelled(ctx: Context, task: Task, ds) -> None:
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


def run_stage2(cfg: Config, out_dir: Path, prior_path: Path | None = None, *,
               resume: bool = False, stop_at: StopHook | None = None) -> FitResult:
    """Train the posterior on the ground-truth anchors (regularised by the prior if given)."""
    from model.priors import Prior, PriorPenalty, init_from_prior

    check_ranges(cfg)
    ctx = Context.create(cfg)
    seed_everything(cfg.run.seed + 1, cfg.run.deterministic)  # stage 2 draws its own streams
    manifest = open_artifacts(cfg)
    check_train_size(cfg)
    check_out_dir(out_dir)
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
    return fit(ctx, model, Task(POSTERIOR_TASK, "multiclass", monitor="NLL"), stage_cfg,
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


def load_trained(cfg: Config, run_dir: Path, device: torch.device, num_anchors: int) -> nn.Module:
    """The selected (best) stage-2 model of a run directory."""
    model = build_model(cfg, num_anchors)
    ck = run_dir / "stage2" / "best.pt"
    if not ck.exists():
        raise TrainingError(f"{run_dir} holds no trained model ({ck} missing); run `shift-train run` first")
    state = load_checkpoint(ck, "cpu")
    _check_posterior_meta(state, ck, cfg, num_anchors)
    _load_weights(model, state, ck)
    set_temperature(model, cfg.stage2.temperature)
    model.to(device)
    load_sn_state(model, state["sn"])
    return model.eval()


def _check_posterior_meta(state: dict[str, Any], path: Path, cfg: Config, num_anchors: int) -> None:
    """A checkpoint's ``meta`` (model.checkpoint) must describe a stage-2 model of these anchors:
    another task (a stage-1 checkpoint put in its place), another K or other anchors is one
    :class:`TrainingError` line naming the file. A checkpoint without ``meta`` (older) passes."""
    import numpy as np

    from model.checkpoint import anchors_sha256

    meta = state.get("meta")
    if not isinstance(meta, dict):
        return
    fix = f"it is not this run's stage-2 model: re-run `shift-train run` (or stage2) into {path.parent.parent}"
    task = meta.get("task")
    if task is not None and task != POSTERIOR_TASK:
        raise TrainingError(f"{path} holds a checkpoint of task {task!r}, not the stage-2 {POSTERIOR_TASK!r}; {fix}")
    k = meta.get("num_anchors")
    if k is not None and k != num_anchors:
        raise TrainingError(f"{path} was trained for K = {k} anchors but {cfg.data.artifacts} has K = {num_anchors}; "
                            f"{fix}, or pass the artifacts it was trained on")
    sha = meta.get("anchors_sha256")
    anchors_path = Path(cfg.data.artifacts) / "anchors.npy"
    if sha and anchors_path.is_file():
        try:
            have = anchors_sha256(np.load(anchors_path))
        except (OSError, ValueError):
            return  # unreadable anchors are the dataset's problem, reported where it is read
        if have != sha:
            raise TrainingError(f"{path} was trained on other anchors than {anchors_path} (anchors sha256 "
                                f"{sha[:12]}... vs {have[:12]}...); {fix}, or pass the artifacts it was trained on")
