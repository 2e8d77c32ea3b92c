"""Worker side of `shift-label build`: the per-process :class:`WorkerState`, the warm-up task and
the per-chunk task (a chunk's raster shard and rule label parts).

A worker loads the devkit, the map indexes, the rules and the rasterizer once (``worker_state``)
and writes its own cache files, so nothing but small summaries travels back to the client.
Rules run through the confined executor of :mod:`pipeline.confine`, one locked-down process per
rule. A worker keeps one set of rule processes warm: they are started for the first chunk and
restarted when a chunk needs another set of rules (its ``rules_todo``: after a changed rule or a
partial resume, chunks may need different rules).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from pipeline import sigint
from pipeline.devkit import load_devkit
from pipeline.labelling.anchors import read_anchors
from pipeline.labelling.cache import (
    label_part,
    raster_part,
    write_marker,
    write_npy_atomic,
    write_parquet_atomic,
)
from pipeline.labelling.manifest import BuildError, canonical_hash
from pipeline.labelling.raster_config import RasterConfig
from pipeline.labelling.samples import Failure
from pipeline.labelling.schema import LABELS_SCHEMA


@dataclass(frozen=True)
class ChunkSpec:
    """One task: a chunk of one split, and which of its outputs are missing."""

    dataroot: str
    version: str
    split: str
    shard: int
    sample_idx: tuple[int, ...]
    tokens: tuple[str, ...]
    base_dir: str
    rules_dir: str
    rules_todo: tuple[tuple[str, str], ...]  # (rule id, sha256) to label
    raster: dict | None  # RasterConfig fields when the raster shard is missing


@dataclass
class WorkerState:
    """What one worker process keeps warm for one dataset (dataroot, version)."""

    nusc: Any  # nuscenes.NuScenes
    helper: Any  # nuscenes.prediction.PredictHelper
    builder: Any = None  # pipeline.rulekit.context.ContextBuilder, made on first use
    rasterizers: dict[str, Any] = field(default_factory=dict)  # canonical_hash(raster cfg) -> rasterizer
    rules: dict[tuple, Any] = field(default_factory=dict)  # (rules_dir, wanted) -> pipeline.confine.RuleExecutor
    anchors: dict[str, np.ndarray] = field(default_factory=dict)  # base_dir -> anchors float64 [K, 12, 2]

    # Read access by field name, as when the state was a dict (``state["rules"]``).
    def __getitem__(self, name: str) -> Any:
        try:
            return getattr(self, name)
        except AttributeError:
            raise KeyError(name) from None

    def get(self, name: str, default: Any = None) -> Any:
        return getattr(self, name, default)


#: (dataroot, version) -> WorkerState; one dataset per worker process at a time.
_WORKER_STATE: dict[tuple[str, str], WorkerState] = {}


def worker_state(dataroot: str, version: str) -> WorkerState:
    """Per-process cache: the devkit, context builder, rasterizers, rules and anchors, loaded once."""
    key = (dataroot, version)
    state = _WORKER_STATE.get(key)
    if state is None:
        nusc, helper = load_devkit(dataroot, version)
        state = WorkerState(nusc=nusc, helper=helper)
        close_rule_processes()
        _WORKER_STATE.clear()  # one dataset per worker process at a time
        _WORKER_STATE[key] = state
    return state


def close_rule_processes() -> None:
    """Stop this process's warm rule processes (every dataset's). A serial build calls it when it
    ends, so no rule process outlives the build in the caller's process; a Dask worker keeps its
    one rule set warm until the next build or its own exit (the processes die with it)."""
    with sigint.held():  # a second Ctrl-C in the middle must not leave some running
        for state in _WORKER_STATE.values():
            for executor in state.rules.values():
                executor.close()
            state.rules.clear()


def _context_builder(state: WorkerState):
    if state.builder is None:
        from pipeline.rulekit.context import ContextBuilder

        # No paths/footprints here: the rule processes build them (pipeline.confine.wire).
        state.builder = ContextBuilder(state.nusc, state.helper, map_indexes=None, geometry=False)
    return state.builder


def _rasterizer(state: WorkerState, cfg: dict):
    key = canonical_hash(cfg)
    if key not in state.rasterizers:
        from pipeline.labelling.raster import make_rasterizer

        state.rasterizers[key] = make_rasterizer(state.helper, RasterConfig(**cfg))
    return state.rasterizers[key]


def _rules(state: WorkerState, rules_dir: str, wanted: tuple[tuple[str, str], ...]):
    """The worker's warm, confined executor for these (id, sha256) rules: each rule in its own
    locked-down process (:mod:`pipeline.confine`). One set per worker at a time: a chunk whose
    rule set differs from the previous chunk's closes those processes and starts new ones."""
    key = (rules_dir, wanted)
    if key not in state.rules:
        from pipeline.confine import RuleExecutor
        from pipeline.rulekit.loader import load_rules

        loaded = {r.id: r for r in load_rules(rules_dir, select=[rid for rid, _ in wanted])}
        for rid, sha in wanted:
            if loaded[rid].sha256 != sha:
                raise BuildError(f"rule {rid} changed during the build (sha256 {loaded[rid].sha256[:12]} != {sha[:12]}); re-run")
        for old in state.rules.values():  # one rule set per worker at a time
            old.close()
        state.rules.clear()
        executor = RuleExecutor([loaded[rid].to_source() for rid, _ in wanted])
        executor.start()
        state.rules[key] = executor
    return state.rules[key]


def _anchors(state: WorkerState, base_dir: str) -> np.ndarray:
    if base_dir not in state.anchors:
        state.anchors[base_dir] = read_anchors(base_dir).anchors.astype(np.float64)
    return state.anchors[base_dir]


def _failure(token: str, stage: str, exc: BaseException, split: str, rule: str = "") -> Failure:
    return Failure(token, stage, type(exc).__name__, (str(exc) or repr(exc))[:500], split, rule)


def labels_table(sample_idx: np.ndarray, tokens: list[str], rule_hash: str, masks: np.ndarray, k: int) -> pa.Table:
    """One labels part: masks bool [n, K] -> the LABELS_SCHEMA columns."""
    masks = np.asarray(masks, dtype=bool).reshape(-1, k)
    n = masks.shape[0]
    offsets = pa.array(np.arange(0, (n + 1) * k, k, dtype=np.int32))
    compliant = pa.ListArray.from_arrays(offsets, pa.array(masks.reshape(-1)))
    n_compliant = masks.sum(axis=1).astype(np.int16)
    return pa.table(
        {
            "sample_idx": pa.array(np.asarray(sample_idx, dtype=np.int32)),
            "token": pa.array(list(tokens), pa.string()),
            "rule_hash": pa.array([rule_hash] * n, pa.string()),
            "n_compliant": pa.array(n_compliant),
            # "active": the rule constrained this sample (at least one anchor violates it); an
            # inactive rule is all-True, as ARTIFACTS.md requires.
            "active": pa.array(n_compliant < k),
            "compliant": compliant,
        },
        schema=LABELS_SCHEMA,
    )


def _label_rules(state: WorkerState, spec: ChunkSpec, anchors: np.ndarray) -> dict:
    """Build each sample's context once (here, trusted code), send the chunk to every rule's
    confined process, write one part per rule (the labelled rows selected with the ok mask)."""
    from pipeline.confine.wire import split_error

    executor = _rules(state, spec.rules_dir, spec.rules_todo)
    builder = _context_builder(state)
    k = anchors.shape[0]
    ctx_fails: list[tuple[str, BaseException]] = []
    contexts, built = [], []  # built: row of each context in the chunk
    for row, token in enumerate(spec.tokens):
        inst, samp = token.split("_")
        try:
            contexts.append(builder.build(inst, samp, anchors))
        except Exception as exc:  # recorded per rule: the sample has no label for any of them
            ctx_fails.append((token, exc))
            continue
        built.append(row)
    results = executor.run(contexts)
    idx_all = np.asarray(spec.sample_idx, dtype=np.int32)[built]
    tokens_all = np.asarray(spec.tokens, dtype=object)[built]
    n_fail = 0
    for rid, sha in spec.rules_todo:
        fails = [_failure(token, "context", exc, spec.split, rid) for token, exc in ctx_fails]
        res = results[rid]  # (no contexts: empty arrays)
        ok = res.ok
        for j in np.flatnonzero(~ok):
            etype, _, _ = split_error(res.errors[j] or "")
            fails.append(Failure(str(tokens_all[j]), "rule", etype, (res.errors[j] or "")[:500], spec.split, rid))
        part = label_part(Path(spec.base_dir), rid, sha, spec.split, spec.shard)
        write_parquet_atomic(labels_table(idx_all[ok], list(tokens_all[ok]), sha, res.masks[ok], k), part)
        write_marker(part, int(ok.sum()), fails)
        n_fail += len(fails)
    return {"label_failures": n_fail}


def _render_rasters(state: WorkerState, spec: ChunkSpec) -> dict:
    cfg = RasterConfig(**spec.raster)
    rasterizer = _rasterizer(state, spec.raster)
    out = np.zeros((len(spec.tokens), *cfg.shape), dtype=np.uint8)
    fails: list[Failure] = []
    for row, token in enumerate(spec.tokens):
        inst, samp = token.split("_")
        try:
            out[row] = rasterizer.render(inst, samp)
        except Exception as exc:  # the row stays black; the failure says so
            fails.append(_failure(token, "raster", exc, spec.split))
    part = raster_part(Path(spec.base_dir), spec.split, spec.shard)
    write_npy_atomic(out, part)
    write_marker(part, len(spec.tokens), fails)
    return {"raster_failures": len(fails)}


def run_chunk(spec: ChunkSpec) -> dict:
    """Task body (runs on a worker): the chunk's missing raster shard and rule parts."""
    state = worker_state(spec.dataroot, spec.version)
    result = {"split": spec.split, "shard": spec.shard, "n": len(spec.tokens), "pid": os.getpid()}
    t0, c0 = time.perf_counter(), time.thread_time()
    if spec.raster is not None:
        result.update(_render_rasters(state, spec))
    t1 = time.perf_counter()
    if spec.rules_todo:
        result.update(_label_rules(state, spec, _anchors(state, spec.base_dir)))
    t2 = time.perf_counter()
    result["t_raster"], result["t_labels"] = t1 - t0, t2 - t1
    result["t_cpu"] = time.thread_time() - c0
    return result


def warm_worker(spec: ChunkSpec, locations: tuple[str, ...] = ()) -> int:
    """Task body: load what every chunk of this build needs (devkit, the map indexes of
    ``locations``, rasterizer, rules, anchors) into the worker's cache, so the chunk stage runs at
    full rate and a worker that cannot read the inputs fails once, before any chunk is queued.
    Returns the worker's pid."""
    state = worker_state(spec.dataroot, spec.version)
    if spec.raster is not None:
        _rasterizer(state, spec.raster)
    if spec.rules_todo:
        _rules(state, spec.rules_dir, spec.rules_todo)
        _anchors(state, spec.base_dir)
        builder = _context_builder(state)
        for location in locations:
            builder.map_index(location)
    return os.getpid()
