"""The trainer's checkpoints: what one says about itself (``meta``), reading one back, and
loading the selected stage-2 model of a run (:func:`load_trained`).

Every stage run directory holds ``last.pt`` (model, optimizer, RNG states, history, the
spectral-norm power-iteration vectors ``sn``; written atomically each epoch: temp file, fsync,
rename) and ``best.pt`` (model and ``sn`` of the epoch with the lowest validation monitor); the
loop that writes them is ``model.training.loop``. Reading one back is one
``model.training.errors.TrainingError`` line when it is missing, corrupt or truncated, of another
format, or holds weights that do not fit the model (:func:`load_checkpoint`, :func:`load_weights`:
the file, the problem and the fix, :func:`stage_fix`: delete the stage's directory and re-run
with --resume); temp files of writes a kill -9 interrupted are never complete and are removed
(:func:`remove_stale_temps`).

Every ``best.pt`` / ``last.pt`` the trainer writes holds, beside the weights, a ``meta`` dict of
plain JSON values (so ``torch.load(path, weights_only=True)`` reads the whole of a ``best.pt``,
:func:`read_checkpoint_meta`; ``last.pt`` also holds the RNG states)::

    format          1
    task            the stage's task name (e.g. "unified-drivability+stop" in stage 1, "posterior")
    config          the run's resolved config (Config.to_dict(), JSON values)
    num_anchors     K
    anchors_sha256  sha256 of the float32 anchors [K, T, 2] (as anchors.json of the dataset)
    dataset_id      the artifacts' manifest dataset_id
    versions        library and CPU versions (model.runtime.library_versions)
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from model.config import Config
from model.data.schema import anchors_sha256  # re-exported: the checkpoint meta's anchors digest
from model.runtime import first_line
from model.spectral_norm import load_power_iteration_state
from model.training.errors import TrainingError

__all__ = ["CHECKPOINT_FORMAT", "anchors_sha256", "checkpoint_meta", "load_checkpoint", "load_trained", "load_weights",
           "read_checkpoint_meta", "read_run_json", "remove_stale_temps", "stage_fix"]

CHECKPOINT_FORMAT = 1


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


# ----------------------------------------------------------------------------- reading them back

def stage_fix(run_dir: Path) -> str:
    """The fix of an unusable file of the stage run directory ``run_dir``."""
    return (f"delete {run_dir} and re-run with --resume to retrain that stage from scratch (the other stages "
            "are kept), or start fresh with another --out")


def load_checkpoint(path: Path, device: torch.device | str, keys: tuple[str, ...] = ("model", "sn")) -> dict[str, Any]:
    """torch.load a checkpoint of this trainer; a missing, corrupt or truncated file (or one of
    another format) is one :class:`TrainingError` line: the file, the problem and the fix."""
    run_dir = path.parent
    if not path.is_file():
        raise TrainingError(f"{path} is missing although the stage is recorded as started; {stage_fix(run_dir)}")
    try:
        ck = torch.load(path, map_location=device, weights_only=False)
    except Exception as e:  # noqa: BLE001 - zip, pickle, EOF, IO: all mean an unusable file
        raise TrainingError(f"{path} is corrupt or truncated ({type(e).__name__}: {first_line(e)}); "
                            f"{stage_fix(run_dir)}") from None
    missing = [k for k in keys if not isinstance(ck, dict) or k not in ck]
    if missing:
        raise TrainingError(f"{path} is not a checkpoint of this trainer (it lacks {missing}); {stage_fix(run_dir)}")
    return ck


def load_weights(model: nn.Module, ck: dict[str, Any], path: Path) -> None:
    """The weights and the power-iteration vectors of checkpoint ``ck`` (read from ``path``) into
    ``model`` (or the module inside its DDP wrapper)."""
    from model.training.context import unwrap

    try:
        unwrap(model).load_state_dict(ck["model"])
        load_power_iteration_state(unwrap(model), ck["sn"])
    except (RuntimeError, KeyError, ValueError, TypeError) as e:
        raise TrainingError(f"{path} holds weights that do not fit this model ({first_line(e)}); "
                            f"{stage_fix(path.parent)}") from None


def read_run_json(path: Path, run_dir: Path) -> Any:
    """A JSON file the trainer wrote into ``run_dir`` (done.json, metrics.json); unreadable: one line."""
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise TrainingError(f"{path} cannot be read ({type(e).__name__}: {first_line(e)}); "
                            f"{stage_fix(run_dir)}") from None


def remove_stale_temps(run_dir: Path) -> None:
    """Temp files of writes that a kill -9 interrupted (`.<name>.<rand>.tmp`): never complete."""
    for tmp in run_dir.glob(".*.tmp"):
        with contextlib.suppress(OSError):
            tmp.unlink()


def load_trained(cfg: Config, run_dir: Path, device: torch.device, num_anchors: int) -> nn.Module:
    """The selected (best) stage-2 model of a run directory."""
    from model.builders import build_model, set_temperature

    model = build_model(cfg, num_anchors)
    ck = run_dir / "stage2" / "best.pt"
    if not ck.exists():
        raise TrainingError(f"{run_dir} holds no trained model ({ck} missing); run `shift-train run` first")
    state = load_checkpoint(ck, "cpu")
    _check_posterior_meta(state, ck, cfg, num_anchors)
    load_weights(model, state, ck)
    set_temperature(model, cfg.stage2.temperature)
    model.to(device)
    load_power_iteration_state(model, state["sn"])
    return model.eval()


def _check_posterior_meta(state: dict[str, Any], path: Path, cfg: Config, num_anchors: int) -> None:
    """A checkpoint's ``meta`` must describe a stage-2 model of these anchors: another task (a
    stage-1 checkpoint put in its place), another K or other anchors is one
    :class:`TrainingError` line naming the file. A checkpoint without ``meta`` (older) passes."""
    from model.training.tasks import POSTERIOR_TASK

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
