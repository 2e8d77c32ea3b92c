"""Where a training run runs and what it reads: the device, the process group and AMP
(:class:`Context`), the artifacts (:func:`open_artifacts`), their datasets (:func:`make_dataset`)
and loaders (:func:`train_loader`, :func:`eval_loader`: both made by
``model.data.dataset.make_loader``, the package's one loader path).

Devices: ``run.device=auto`` picks CUDA when visible; AMP (bf16, fp16 + GradScaler where bf16 is
missing) only on CUDA; losses and metrics are computed in float32. DDP: launched with
``torchrun --nproc_per_node N -m model.cli run ...``; every rank trains on its
``DistributedSampler`` shard (:func:`train_loader`) and :func:`unwrap` gives the module inside the
DDP wrapper (what the loop does per rank: ``model.training.loop``).
"""

from __future__ import annotations

from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import DataLoader, DistributedSampler

from model.config import Config
from model.runtime import DistInfo, init_distributed, resolve_device
from model.training.errors import TrainingError

__all__ = ["Context", "eval_loader", "gp_of", "head_of", "make_dataset", "open_artifacts", "train_loader", "unwrap"]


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


def unwrap(model: nn.Module) -> nn.Module:
    """The module inside a DistributedDataParallel wrapper (else ``model`` itself)."""
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model


def head_of(model: nn.Module):
    return unwrap(model).head


def gp_of(model: nn.Module):
    """The head's RandomFeatureGP, or None (softmax head)."""
    return head_of(model).gp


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
    """The ``role`` samples of the artifacts (the train role after the seeded ``data.fraction``)
    with the labels of ``rule_names``."""
    from model.data import ArtifactDataset

    fraction = cfg.data.fraction if role == "train" else 1.0
    return ArtifactDataset(cfg.data.artifacts, role, rules=rule_names or None, city=city or None,
                           fraction=fraction, seed=cfg.run.seed)


def train_loader(ctx: Context, ds, batch_size: int) -> tuple[DataLoader, DistributedSampler]:
    """Shuffled loader whose order depends only on (seed, epoch): `sampler.set_epoch(e)`."""
    from model.data.dataset import make_loader

    sampler = DistributedSampler(ds, num_replicas=ctx.dist.world_size, rank=ctx.dist.rank,
                                 shuffle=True, seed=ctx.cfg.run.seed, drop_last=False)
    per_rank = len(sampler)  # this rank's share (the sampler pads it to ceil(N / world_size))
    if per_rank < 2:
        raise TrainingError(f"{len(ds)} training sample(s) ({per_rank} per process): training needs at least 2 "
                            "(BatchNorm); raise data.fraction or build a larger dataset")
    # a lone 1-sample batch breaks BN: with more samples than a batch the partial last batch is
    # dropped; with fewer, the one batch holds them all (>= 2)
    drop_last = per_rank > batch_size
    loader = make_loader(ds, batch_size, num_workers=ctx.cfg.data.num_workers, seed=None, drop_last=drop_last,
                         pin_memory=ctx.device.type == "cuda", sampler=sampler)
    return loader, sampler


def eval_loader(ctx: Context, ds) -> DataLoader:
    """The samples of ``ds`` in order, ``data.eval_batch_size`` at a time (no persistent workers)."""
    from model.data.dataset import make_loader

    return make_loader(ds, ctx.cfg.data.eval_batch_size, num_workers=ctx.cfg.data.num_workers, seed=None,
                       pin_memory=ctx.device.type == "cuda", persistent_workers=False)
