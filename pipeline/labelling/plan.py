"""What a build is asked to do and what it will do: :class:`BuildConfig`, its validation (before
anything is written), the base key that names the cache directory, and the chunk plan (which
chunks of which split still miss their raster shard or rule parts)."""

from __future__ import annotations

import os
from dataclasses import dataclass, fields
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pyarrow as pa

from pipeline.labelling.cache import label_part, part_done, raster_part
from pipeline.labelling.manifest import BuildError, canonical_hash
from pipeline.labelling.raster_config import RasterConfig, get_preset
from pipeline.labelling.samples import VERSION_SPLITS
from pipeline.labelling.schema import ARTIFACT_SCHEMA_VERSION
from pipeline.labelling.worker import ChunkSpec

DEFAULT_CHUNK_SIZE = 64


@dataclass
class BuildConfig:
    """Everything `shift-label build` takes (see the CLI for the meaning of each option)."""

    dataroot: str
    version: str
    out: str
    rules_dir: str = "rules"
    rules: tuple[str, ...] | None = None  # None: every approved rule in rules_dir
    raster: str = "cpu"
    renderer: str = "fast"  # "fast" (our re-implementation) or "devkit" (its InputRepresentation)
    anchors_k: int = 415
    anchors_pkl: str | None = None
    workers: int | None = None  # None: one per core; 0: in-process, serial
    scheduler: str | None = None  # address of an external Dask scheduler
    scheduler_file: str | None = None  # or the JSON file it wrote (`dask scheduler --scheduler-file`)
    seed: int = 0
    chunk_size: int = DEFAULT_CHUNK_SIZE
    max_cover: int = 8000
    standstill_anchor: bool = True
    limit: int | None = None  # N strided tokens of each split (quick builds, tests, benches)
    quiet: bool = False
    #: A rule that fails (raises, times out, returns garbage) on more than this fraction of the
    #: samples stops the build before the dataset is published (its labels would be mostly holes).
    max_rule_failures: float = 0.01


class ValidatedInputs(NamedTuple):
    """The checked inputs of a build (resolved paths, the loaded approved rules)."""

    dataroot: Path
    rules_dir: Path
    rules: list  # pipeline.rulekit.loader rules, in selection order


class ChunkPlan(NamedTuple):
    pending: list[ChunkSpec]  # the chunks to run
    skipped: int  # chunks already complete in the cache
    layout: list[tuple[str, int, int]]  # (split, shard, rows) of every chunk


def default_rules_dir() -> Path:
    """Where `shift-label build` finds rules without ``--rules-dir``: the workspace's
    (``$SHIFT_WORKSPACE/rules``, else ``./rules`` when it exists), else the shipped rules, so the
    command works from any directory."""
    from pipeline.rulekit.loader import DEFAULT_RULES_DIR

    ws = os.environ.get("SHIFT_WORKSPACE")
    if ws:
        return Path(ws) / "rules"
    return Path("rules") if Path("rules").is_dir() else DEFAULT_RULES_DIR


def max_workers() -> int:
    """The most Dask workers a local build starts: 4 per core."""
    return 4 * (os.cpu_count() or 1)


def check_numbers(cfg: BuildConfig) -> None:
    """Every numeric setting, before anything starts (a negative worker count would start a
    cluster with no workers and wait forever)."""
    bad = []
    if cfg.workers is not None and cfg.workers < 0:
        bad.append(f"--workers {cfg.workers} (use 0 for in-process, or a positive count)")
    if cfg.workers is not None and cfg.workers > max_workers():
        bad.append(f"--workers {cfg.workers} (at most {max_workers()}: 4 per core of this machine; each worker "
                   "holds the devkit and the maps, about 0.5-1 GB)")
    if not 0 <= cfg.seed < 2**32:
        bad.append(f"--seed {cfg.seed} (must be in 0 .. 2^32-1)")
    if cfg.chunk_size < 1:
        bad.append(f"--chunk-size {cfg.chunk_size} (must be >= 1)")
    if cfg.anchors_k < 1:
        bad.append(f"--anchors-k {cfg.anchors_k} (must be >= 1)")
    if cfg.limit is not None and cfg.limit < 1:
        bad.append(f"--limit {cfg.limit} (must be >= 1; leave it out for every token)")
    if cfg.max_cover < 1:
        bad.append(f"max_cover {cfg.max_cover} (must be >= 1)")
    if not 0.0 <= cfg.max_rule_failures <= 1.0:
        bad.append(f"--max-rule-failures {cfg.max_rule_failures} (a fraction in [0, 1])")
    if cfg.scheduler and cfg.scheduler_file:
        bad.append("--scheduler and --scheduler-file together (pass one of them)")
    if cfg.scheduler_file and not Path(cfg.scheduler_file).is_file():
        bad.append(f"--scheduler-file {cfg.scheduler_file} (no such file: the JSON that "
                   "`dask scheduler --scheduler-file` writes)")
    if bad:
        raise BuildError("invalid setting(s): " + "; ".join(bad))


def validate_inputs(cfg: BuildConfig) -> ValidatedInputs:
    """Everything that can be checked before anything is written; returns (dataroot, rules_dir, rules)."""
    if cfg.version not in VERSION_SPLITS:
        raise BuildError(f"unknown --version {cfg.version!r}; use one of {', '.join(VERSION_SPLITS)}")
    dataroot = Path(cfg.dataroot).resolve()
    if not dataroot.is_dir():
        raise BuildError(f"--dataroot {cfg.dataroot} does not exist; point it at a nuScenes root (or run `shift-label world`)")
    if not (dataroot / cfg.version).is_dir():
        present = sorted(p.name for p in dataroot.glob("v1.0-*") if p.is_dir())
        raise BuildError(
            f"{dataroot} has no {cfg.version}/ table directory (found: {', '.join(present) or 'none'}); "
            f"pass the --version that the dataroot holds"
        )
    out = Path(cfg.out)
    if (out / "manifest.json").is_file() or out.resolve() == dataroot:
        what = "a published dataset directory" if (out / "manifest.json").is_file() else "the dataroot itself"
        raise BuildError(f"--out {cfg.out} is {what}: pass the folder that holds datasets (the --out of the "
                         "build that made it), or a new one")
    from pipeline.labelling.inputs import check_prediction_split

    check_prediction_split(dataroot)
    try:
        get_preset(cfg.raster, cfg.renderer)
    except ValueError as exc:
        raise BuildError(str(exc)) from None
    if cfg.anchors_k < 1:
        raise BuildError("--anchors-k must be positive")
    if cfg.chunk_size < 1:
        raise BuildError("--chunk-size must be positive")
    from pipeline.rulekit.loader import RuleIntegrityError, load_rules

    rules_dir = Path(cfg.rules_dir).resolve()
    if not rules_dir.is_dir():
        raise BuildError(f"--rules-dir {cfg.rules_dir} does not exist")
    try:
        rules = load_rules(rules_dir, select=list(cfg.rules) if cfg.rules else None)
    except RuleIntegrityError as exc:
        raise BuildError(f"rule integrity check failed: {exc}") from None
    except (KeyError, ValueError, FileNotFoundError) as exc:
        raise BuildError(f"cannot load rules from {rules_dir}: {exc}") from None
    if not rules:
        raise BuildError(f"no approved rules in {rules_dir}; approve one with `shift-rules review`")
    return ValidatedInputs(dataroot, rules_dir, rules)


def base_key(identity: dict, cfg: BuildConfig, raster: RasterConfig, pkl_sha: str | None) -> str:
    """The cache key of the base (samples, anchors, rasters): the dataroot identity and every
    setting they depend on, hashed (16 hex digits)."""
    return canonical_hash(
        {
            "identity": identity,
            "anchors": {"k": cfg.anchors_k, "pkl": pkl_sha, "seed": cfg.seed, "max_cover": cfg.max_cover,
                        "standstill": cfg.standstill_anchor},
            "raster": raster.as_dict(),
            "chunk_size": cfg.chunk_size,
            "limit": cfg.limit,
            "seed": cfg.seed,
            "schema_version": ARTIFACT_SCHEMA_VERSION,
        }
    )[:16]


#: The build settings that change a dataset's content besides those :func:`dataset_id` hashes by
#: value (dataroot, anchors, rules, raster): the settings of :func:`base_key`. Not among them:
#: where and how it runs (workers, scheduler, rules_dir, quiet) and max_rule_failures (it only
#: decides whether the dataset is published).
CONTENT_SETTINGS: tuple[str, ...] = ("anchors_k", "anchors_pkl", "max_cover", "standstill_anchor", "seed",
                                     "chunk_size", "limit")


def content_settings(cfg: BuildConfig, pkl_sha: str | None) -> dict:
    """The :data:`CONTENT_SETTINGS` of ``cfg`` that differ from their :class:`BuildConfig`
    defaults (``anchors_pkl`` as the sha256 of its content), for
    :func:`pipeline.labelling.manifest.dataset_id`: a default build hashes none of them."""
    defaults = {f.name: f.default for f in fields(BuildConfig)}
    return {name: (pkl_sha if name == "anchors_pkl" else getattr(cfg, name))
            for name in CONTENT_SETTINGS if getattr(cfg, name) != defaults[name]}


def plan_chunks(samples: pa.Table, cfg: BuildConfig, dataroot: Path, rules_dir: Path, base_dir: Path, rules,
                raster: RasterConfig) -> ChunkPlan:
    """(pending ChunkSpecs, number of chunks already complete, chunk index of every split)."""
    splits = np.asarray(samples.column("split").to_pylist(), dtype=object)
    tokens = np.asarray(samples.column("token").to_pylist(), dtype=object)
    pending, skipped, layout = [], 0, []
    for split in VERSION_SPLITS[cfg.version]:
        idx = np.flatnonzero(splits == split)
        for shard, s in enumerate(range(0, len(idx), cfg.chunk_size)):
            rows = idx[s : s + cfg.chunk_size]
            layout.append((split, shard, len(rows)))
            todo = tuple((r.id, r.sha256) for r in rules if not part_done(label_part(base_dir, r.id, r.sha256, split, shard)))
            raster_missing = not part_done(raster_part(base_dir, split, shard), expect_rows=len(rows))
            if not todo and not raster_missing:
                skipped += 1
                continue
            pending.append(
                ChunkSpec(
                    dataroot=str(dataroot),
                    version=cfg.version,
                    split=split,
                    shard=shard,
                    sample_idx=tuple(int(i) for i in rows),
                    tokens=tuple(tokens[rows]),
                    base_dir=str(base_dir),
                    rules_dir=str(rules_dir),
                    rules_todo=todo,
                    raster=raster.as_dict() if raster_missing else None,
                )
            )
    return ChunkPlan(pending, skipped, layout)
