"""What a checkpoint says about itself: enough to know, from the file alone, which config,
anchors and dataset produced it and with which libraries.

Every ``best.pt`` / ``last.pt`` the trainer writes holds, beside the weights, a ``meta`` dict of
plain JSON values (so ``torch.load(path, weights_only=True)`` reads the whole file)::

    format          1
    task            the stage's task name (e.g. "prior" / "posterior")
    config          the run's resolved config (Config.to_dict(), JSON values)
    num_anchors     K
    anchors_sha256  sha256 of the float32 anchors [K, T, 2] (as anchors.json of the dataset)
    dataset_id      the artifacts' manifest dataset_id
    versions        library and CPU versions (model.runtime.library_versions)
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.config import Config

__all__ = ["CHECKPOINT_FORMAT", "anchors_sha256", "checkpoint_meta", "read_checkpoint_meta"]

CHECKPOINT_FORMAT = 1


def anchors_sha256(anchors: torch.Tensor | np.ndarray) -> str:
    """sha256 of the anchors as contiguous float32 bytes (the pipeline's anchors.json digest)."""
    a = anchors.detach().cpu().numpy() if isinstance(anchors, torch.Tensor) else np.asarray(anchors)
    return hashlib.sha256(np.ascontiguousarray(a, dtype=np.float32).tobytes()).hexdigest()


def checkpoint_meta(cfg: Config, anchors: torch.Tensor, task: str) -> dict[str, Any]:
    """The ``meta`` dict of a checkpoint (plain JSON values only)."""
    from model.runtime import library_versions

    # the trainer opened and validated this manifest before training: reading it again is safe
    dataset_id = json.loads((Path(cfg.data.artifacts) / "manifest.json").read_text()).get("dataset_id")
    meta = {"format": CHECKPOINT_FORMAT, "task": task, "config": cfg.to_dict(),
            "num_anchors": int(anchors.shape[0]), "anchors_sha256": anchors_sha256(anchors),
            "dataset_id": dataset_id, "versions": library_versions()}
    return json.loads(json.dumps(meta, default=str))  # JSON values only: weights_only loads it


def read_checkpoint_meta(path: str | Path) -> dict[str, Any] | None:
    """The ``meta`` of a checkpoint, read with ``weights_only=True``; None for a checkpoint written
    before checkpoints carried it."""
    ck = torch.load(Path(path), map_location="cpu", weights_only=True)
    meta = ck.get("meta") if isinstance(ck, dict) else None
    return meta if isinstance(meta, dict) else None
