"""Run identity: what a run's outputs depend on, recorded beside them, so that a finished run
(or a stage-1 prior) is continued or reused only for the same inputs.

* :func:`run_identity`: a stage-2 run's (the config less :data:`_NOT_IDENTITY`, and the
  artifacts' dataset id), in run.json; ``--resume`` refuses a run of another identity
  (:func:`check_resumable`, naming what differs: :func:`identity_mismatch`).
* :func:`stage1_identity`: a stage-1 prior's (dataset id, seed, the data and model settings it
  depends on, the stage1 section), and :func:`stage1_key`, its hash: the cache key under which
  ``shift-train experiment`` shares one prior between the models that need the same.
* :func:`write_run_metadata`: config.json / config.toml, seed, library versions, the artifacts'
  identity, ``config_hash`` and the run identity, written into the run directory (run.json).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from model.config import Config, config_hash, dump_toml
from model.runtime import atomic_write_json, atomic_write_text, library_versions
from model.training.errors import TrainingError

__all__ = ["check_resumable", "identity_mismatch", "run_identity", "stage1_identity", "stage1_key",
           "write_run_metadata"]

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
