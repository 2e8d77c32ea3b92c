"""The `shift-label build` job: samples, anchors, rasters and rule labels on dask.distributed.

Layout and caching (the design behind resume and "a changed rule re-labels only that rule"):

    <out>/cache/base-<base_key>/            everything that depends only on the *base*: the
        base.json                             dataroot identity, the anchor config (K, pkl, seed),
        samples.parquet, anchors.npy/.json    the raster config, the chunk size, the schema version
        sample_failures.parquet
        rasters/<split>-<shard>.npy (+ .done.json marker with the shard's failures)
        labels/rule=<id>/sha=<rule sha256[:16]>/split=<split>/part-<shard>.parquet (+ .done.json)
    <out>/<dataset_id>/                     the artifact of ARTIFACTS.md, assembled by hard links
                                            (copy where links fail) from the cache, manifest last

Every cache file is written to a hidden temp name and ``os.replace``d; a chunk counts as done
when its ``.done.json`` marker (written after the part) exists and the part's Parquet footer
reads back with the marker's row count. Re-running after a kill or a lost worker therefore runs
only the chunks without markers and never duplicates rows (part names are deterministic per
chunk). A rule whose sha256 changed gets a new ``sha=`` directory: only its chunks run; the
other rules' parts are reused. A corrupt cached part is a hard error naming the file.

Tasks are chunks of ``chunk_size`` samples of one split (about 1-2 s each); a worker loads the
devkit, the map indexes, the rules and the rasterizer once (``_worker_state``) and writes its own
files, so nothing but small summaries travels back to the client. Before any chunk is queued,
``warm_worker`` runs once on every connected worker: a worker that cannot read the inputs stops
the build with one error naming it, and the manifest's timings separate that start-up
(``workers_start``) and the cluster's close (``workers_stop``) from the chunk stage
(``rasters`` + ``labels``, with the workers' summed task wall and CPU time beside it).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import sigint
from pipeline.labelling.anchors import (
    AnchorSet,
    closest_anchor,
    cover_exactly_k,
    load_anchor_pkl,
    read_anchors,
    save_anchors,
)
from pipeline.labelling.manifest import (
    BuildError,
    atomic_target,
    atomic_write_json,
    canonical_hash,
    dataroot_identity,
    dataset_id,
    is_write_error,
    library_versions,
    read_dataset_manifest,
    utc_now,
    write_failed,
)
from pipeline.labelling.raster import RasterConfig, get_preset
from pipeline.labelling.samples import VERSION_SPLITS, Failure, collect_samples, failures_table
from pipeline.labelling.schema import (
    ARTIFACT_SCHEMA_VERSION,
    LABELS_SCHEMA,
    RULE_SETS,
    SAMPLES_SCHEMA,
    labels_part_path,
    raster_file_name,
)
from pipeline.progress import counting_progress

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
    scheduler: str | None = None
    seed: int = 0
    chunk_size: int = DEFAULT_CHUNK_SIZE
    max_cover: int = 8000
    standstill_anchor: bool = True
    limit: int | None = None  # N strided tokens of each split (quick builds, tests, benches)
    quiet: bool = False
    #: A rule that fails (raises, times out, returns garbage) on more than this fraction of the
    #: samples stops the build before the dataset is published (its labels would be mostly holes).
    max_rule_failures: float = 0.01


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
class BuildResult:
    dataset_dir: Path
    dataset_id: str
    manifest: dict
    chunks_run: int = 0
    chunks_skipped: int = 0
    timings: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------- cache paths


def rule_cache_dir(base_dir: Path, rule_id: str, sha: str, split: str) -> Path:
    return Path(base_dir) / "labels" / f"rule={rule_id}" / f"sha={sha[:16]}" / f"split={split}"


def label_part(base_dir: Path, rule_id: str, sha: str, split: str, shard: int) -> Path:
    return rule_cache_dir(base_dir, rule_id, sha, split) / f"part-{shard:05d}.parquet"


def raster_part(base_dir: Path, split: str, shard: int) -> Path:
    return Path(base_dir) / "rasters" / raster_file_name(split, shard)


def marker_of(part: Path) -> Path:
    return part.with_name(part.name.rsplit(".", 1)[0] + ".done.json")


def _part_done(part: Path, expect_rows: int | None = None) -> bool:
    """True when the part and its marker exist and agree; raises BuildError on a corrupt part."""
    marker = marker_of(part)
    if not (marker.exists() and part.exists()):
        return False
    try:
        meta = json.loads(marker.read_text())
    except json.JSONDecodeError:
        return False  # a marker is written atomically; an unreadable one is treated as absent
    try:
        if part.suffix == ".parquet":
            rows = pq.read_metadata(part).num_rows
        else:
            rows = int(np.load(part, mmap_mode="r").shape[0])
    except Exception as exc:
        raise BuildError(
            f"corrupt cached part {part} ({type(exc).__name__}: {exc}); delete it and its "
            f"{marker.name} and re-run the build to recompute that chunk"
        ) from None
    if rows != meta.get("rows") or (expect_rows is not None and rows != expect_rows and part.suffix == ".npy"):
        raise BuildError(
            f"cached part {part} has {rows} rows but its marker says {meta.get('rows')}; delete both and re-run"
        )
    return True


def _marker_failures(part: Path) -> list[Failure]:
    meta = json.loads(marker_of(part).read_text())
    return [Failure(**f) for f in meta.get("failures", [])]


# ----------------------------------------------------------------------------- worker side

_WORKER_STATE: dict = {}


def _apply_devkit_shims() -> None:
    try:
        from pipeline import devkit_compat
    except ImportError:  # the shims module ships with the world package
        return
    devkit_compat.apply()


def load_devkit(dataroot: str, version: str):
    """(NuScenes, PredictHelper) with the project's devkit shims applied."""
    _apply_devkit_shims()
    from nuscenes import NuScenes
    from nuscenes.prediction import PredictHelper

    nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
    return nusc, PredictHelper(nusc)


def _worker_state(dataroot: str, version: str) -> dict:
    """Per-process cache: the devkit, context builder, rasterizers, rules and anchors, loaded once."""
    key = (dataroot, version)
    state = _WORKER_STATE.get(key)
    if state is None:
        nusc, helper = load_devkit(dataroot, version)
        state = {"nusc": nusc, "helper": helper, "builder": None, "rasterizers": {}, "rules": {}, "anchors": {}}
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
            for executor in state["rules"].values():
                executor.close()
            state["rules"].clear()


def _context_builder(state: dict):
    if state["builder"] is None:
        from pipeline.rulekit.context import ContextBuilder

        # No paths/footprints here: the rule processes build them (pipeline.confine.wire).
        state["builder"] = ContextBuilder(state["nusc"], state["helper"], map_indexes=None, geometry=False)
    return state["builder"]


def _rasterizer(state: dict, cfg: dict):
    key = canonical_hash(cfg)
    if key not in state["rasterizers"]:
        from pipeline.labelling.raster import make_rasterizer

        state["rasterizers"][key] = make_rasterizer(state["helper"], RasterConfig(**cfg))
    return state["rasterizers"][key]


def _rules(state: dict, rules_dir: str, wanted: tuple[tuple[str, str], ...]):
    """The worker's warm, confined executor for these (id, sha256) rules: each rule in its own
    locked-down process (:mod:`pipeline.confine`), started once per worker."""
    key = (rules_dir, wanted)
    if key not in state["rules"]:
        from pipeline.confine import RuleExecutor
        from pipeline.rulekit.loader import load_rules

        loaded = {r.id: r for r in load_rules(rules_dir, select=[rid for rid, _ in wanted])}
        for rid, sha in wanted:
            if loaded[rid].sha256 != sha:
                raise BuildError(f"rule {rid} changed during the build (sha256 {loaded[rid].sha256[:12]} != {sha[:12]}); re-run")
        for old in state["rules"].values():  # one rule set per worker at a time
            old.close()
        state["rules"].clear()
        executor = RuleExecutor([loaded[rid].to_source() for rid, _ in wanted])
        executor.start()
        state["rules"][key] = executor
    return state["rules"][key]


def _anchors(state: dict, base_dir: str) -> np.ndarray:
    if base_dir not in state["anchors"]:
        state["anchors"][base_dir] = read_anchors(base_dir).anchors.astype(np.float64)
    return state["anchors"][base_dir]


def _failure(token: str, stage: str, exc: BaseException, split: str, rule: str = "") -> Failure:
    return Failure(token, stage, type(exc).__name__, (str(exc) or repr(exc))[:500], split, rule)


def _write_parquet_atomic(table: pa.Table, path: Path) -> None:
    with atomic_target(path) as tmp:
        pq.write_table(table, tmp)


def _write_npy_atomic(arr: np.ndarray, path: Path) -> None:
    with atomic_target(path) as tmp, open(tmp, "wb") as fh:  # a short write is a full disk (atomic)
        np.save(fh, arr)


def _write_marker(part: Path, rows: int, failures: list[Failure], extra: dict | None = None) -> None:
    atomic_write_json(marker_of(part), {"rows": rows, "failures": [f.__dict__ for f in failures], **(extra or {})})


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


def _label_rules(state: dict, spec: ChunkSpec, anchors: np.ndarray) -> dict:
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
        _write_parquet_atomic(labels_table(idx_all[ok], list(tokens_all[ok]), sha, res.masks[ok], k), part)
        _write_marker(part, int(ok.sum()), fails)
        n_fail += len(fails)
    return {"label_failures": n_fail}


def _render_rasters(state: dict, spec: ChunkSpec) -> dict:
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
    _write_npy_atomic(out, part)
    _write_marker(part, len(spec.tokens), fails)
    return {"raster_failures": len(fails)}


def run_chunk(spec: ChunkSpec) -> dict:
    """Task body (runs on a worker): the chunk's missing raster shard and rule parts."""
    state = _worker_state(spec.dataroot, spec.version)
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
    state = _worker_state(spec.dataroot, spec.version)
    if spec.raster is not None:
        _rasterizer(state, spec.raster)
    if spec.rules_todo:
        _rules(state, spec.rules_dir, spec.rules_todo)
        _anchors(state, spec.base_dir)
        builder = _context_builder(state)
        for location in locations:
            builder.map_index(location)
    return os.getpid()


# ----------------------------------------------------------------------------- client side


def default_rules_dir() -> Path:
    """Where `shift-label build` finds rules without ``--rules-dir``: the workspace's
    (``$SHIFT_WORKSPACE/rules``, else ``./rules`` when it exists), else the shipped rules, so the
    command works from any directory."""
    from pipeline.rulekit.loader import DEFAULT_RULES_DIR

    ws = os.environ.get("SHIFT_WORKSPACE")
    if ws:
        return Path(ws) / "rules"
    return Path("rules") if Path("rules").is_dir() else DEFAULT_RULES_DIR


def _say(cfg: BuildConfig, msg: str) -> None:
    if not cfg.quiet:
        from rich.console import Console

        Console(stderr=True).print(msg, highlight=False)


def _validate_inputs(cfg: BuildConfig):
    """Everything that can be checked before anything is written; returns (dataroot, rules)."""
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
    return dataroot, rules_dir, rules


def _base_key(identity: dict, cfg: BuildConfig, raster: RasterConfig, pkl_sha: str | None) -> str:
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


def _build_base(cfg: BuildConfig, nusc, helper, dataroot: Path, base_dir: Path, raster: RasterConfig, timings: dict) -> None:
    """samples.parquet + anchors + sample failures of the base (computed in memory, then written)."""
    from rich.progress import Progress

    from pipeline.labelling.samples import split_tokens

    t0 = time.perf_counter()
    n_tokens = len(split_tokens(str(dataroot), cfg.version, cfg.limit))
    with Progress(disable=cfg.quiet, transient=True) as prog:
        task = prog.add_task("samples", total=n_tokens)
        tab, failures = collect_samples(
            nusc, helper, str(dataroot), cfg.version, cfg.seed, progress=lambda: prog.advance(task), limit=cfg.limit
        )
    if len(tab) == 0:
        raise BuildError(f"the challenge split of {cfg.version} in {dataroot} has no usable samples")
    timings["samples"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    roles = tab.role_array()
    if cfg.anchors_pkl:
        try:
            aset = load_anchor_pkl(cfg.anchors_pkl)
        except ValueError as exc:
            raise BuildError(str(exc)) from None
    else:
        train = tab.future[roles == "train"]
        try:
            aset = cover_exactly_k(train, cfg.anchors_k, max_cover=cfg.max_cover, seed=cfg.seed,
                                   standstill=cfg.standstill_anchor)
        except ValueError as exc:
            raise BuildError(str(exc)) from None
    gt_class, gt_distance = closest_anchor(tab.future, aset.anchors)
    timings["anchors"] = time.perf_counter() - t0

    n = len(tab)
    splits = np.asarray(tab.split, dtype=object)
    raster_file = np.empty(n, dtype=object)
    raster_row = np.zeros(n, dtype=np.int32)
    for split in VERSION_SPLITS[cfg.version]:
        idx = np.flatnonzero(splits == split)
        for j, i in enumerate(idx):
            raster_file[i] = raster_file_name(split, j // cfg.chunk_size)
            raster_row[i] = j % cfg.chunk_size
    table = pa.table(
        {
            "sample_idx": pa.array(np.arange(n, dtype=np.int32)),
            "token": tab.token,
            "instance_token": tab.instance_token,
            "sample_token": tab.sample_token,
            "split": tab.split,
            "role": tab.role,
            "location": tab.location,
            "city": tab.city,
            "scene_name": tab.scene_name,
            "timestamp_us": pa.array(tab.timestamp_us, pa.int64()),
            "x": tab.x,
            "y": tab.y,
            "yaw": tab.yaw,
            "velocity": tab.velocity,
            "acceleration": tab.acceleration,
            "yaw_rate": tab.yaw_rate,
            "state_nan_mask": tab.state_nan_mask,
            "future": pa.FixedSizeListArray.from_arrays(pa.array(tab.future.reshape(-1)), 24),
            "gt_class": gt_class,
            "gt_distance": gt_distance,
            "raster_file": raster_file.tolist(),
            "raster_row": raster_row,
        },
        schema=SAMPLES_SCHEMA,
    )
    base_dir.mkdir(parents=True, exist_ok=True)
    save_anchors(aset, base_dir)
    _write_parquet_atomic(failures_table(failures), base_dir / "sample_failures.parquet")
    _write_parquet_atomic(table, base_dir / "samples.parquet")
    atomic_write_json(base_dir / "base.json", {"created_utc": utc_now(), "timings_s": dict(timings), "rows": n})


def _plan_chunks(samples: pa.Table, cfg: BuildConfig, dataroot: Path, rules_dir: Path, base_dir: Path, rules, raster: RasterConfig):
    """(pending ChunkSpecs, number of chunks already complete, chunk index of every split)."""
    splits = np.asarray(samples.column("split").to_pylist(), dtype=object)
    tokens = np.asarray(samples.column("token").to_pylist(), dtype=object)
    pending, skipped, layout = [], 0, []
    for split in VERSION_SPLITS[cfg.version]:
        idx = np.flatnonzero(splits == split)
        for shard, s in enumerate(range(0, len(idx), cfg.chunk_size)):
            rows = idx[s : s + cfg.chunk_size]
            layout.append((split, shard, len(rows)))
            todo = tuple((r.id, r.sha256) for r in rules if not _part_done(label_part(base_dir, r.id, r.sha256, split, shard)))
            raster_missing = not _part_done(raster_part(base_dir, split, shard), expect_rows=len(rows))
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
    return pending, skipped, layout


def _run_serial(pending: list[ChunkSpec], locations: tuple[str, ...], on_done, on_ready) -> None:
    try:
        warm_worker(pending[0], locations)
        on_ready()
        for spec in pending:
            on_done(run_chunk(spec))
    finally:
        close_rule_processes()


def _warm_workers(client, spec: ChunkSpec, locations: tuple[str, ...] = ()) -> None:
    """Run :func:`warm_worker` once on every worker connected now (workers that join later load
    lazily in their first chunk); a failure names the worker and stops the build before any
    chunk runs."""
    workers = sorted(client.scheduler_info()["workers"])
    futures = [
        client.submit(warm_worker, spec, locations, workers=[w], allow_other_workers=False, pure=False,
                      key=f"warm-{i}-{os.getpid()}")
        for i, w in enumerate(workers)
    ]
    for w, fut in zip(workers, futures, strict=True):
        try:
            fut.result()
        except Exception as exc:
            raise BuildError(
                f"Dask worker {w} cannot load the build's inputs ({format_exception(exc)}); every worker "
                f"must see --dataroot {spec.dataroot}, the rules and the output directory at the same paths"
            ) from None


def _run_dask(pending: list[ChunkSpec], locations: tuple[str, ...], cfg: BuildConfig, on_done, on_ready) -> None:
    import logging

    from distributed import Client, LocalCluster, as_completed

    cluster = None
    if cfg.scheduler:
        try:
            client = Client(cfg.scheduler, timeout="10s")
        except (OSError, TimeoutError) as exc:
            raise BuildError(f"cannot reach the Dask scheduler at {cfg.scheduler}: {exc}") from None
    else:
        import dask

        n_workers = cfg.workers or os.cpu_count() or 1
        # The workers' statistical profiler samples every thread's stack each 10 ms; on a
        # 2-core machine that costs the labelling ~5 % (ecosystem.md §6). The Nanny hands this
        # config to the worker processes it spawns. The dashboard works, without its profile tab.
        with dask.config.set({"distributed.worker.profile.enabled": False}):
            cluster = LocalCluster(
                processes=True,
                n_workers=n_workers,
                threads_per_worker=1,
                dashboard_address="127.0.0.1:0",
                silence_logs=logging.ERROR,
            )
        client = Client(cluster)
    try:
        _say(cfg, f"Dask dashboard: {client.dashboard_link}")
        _warm_workers(client, pending[0], locations)
        on_ready()
        futures = [client.submit(run_chunk, spec, key=f"chunk-{spec.split}-{spec.shard}-{os.getpid()}", pure=False) for spec in pending]
        first_error: BaseException | None = None
        for fut in as_completed(futures):
            try:
                on_done(fut.result())
            except Exception as exc:
                first_error = first_error or exc
        if first_error is not None:
            raise first_error
    finally:
        if cluster is not None:
            _quiet_shutdown(client)
        client.close()
        if cluster is not None:
            cluster.close()


def _drop_heartbeat_error(record) -> bool:
    """logging filter: False for the worker's "Failed to communicate with scheduler during
    heartbeat" record."""
    return not record.getMessage().startswith("Failed to communicate with scheduler during heartbeat")


def _install_heartbeat_filter() -> None:
    import logging

    logging.getLogger("distributed.worker").addFilter(_drop_heartbeat_error)


def _quiet_shutdown(client) -> None:
    """Before our own LocalCluster closes: a worker whose heartbeat races the scheduler's close
    logs a benign ERROR with a traceback (dask/distributed#7105; seen in 3 of about 100 closes on
    the 2-core machine, all under load). Filter exactly that record on the workers; nothing else is silenced. A
    worker already gone cannot log it, so a failed call changes nothing and is not an error."""
    import contextlib

    from distributed.comm.core import CommClosedError

    with contextlib.suppress(CommClosedError, OSError, TimeoutError):
        client.run(_install_heartbeat_filter)


def _link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _check_numbers(cfg: BuildConfig) -> None:
    """Every numeric setting, before anything starts (a negative worker count would start a
    cluster with no workers and wait forever)."""
    bad = []
    if cfg.workers is not None and cfg.workers < 0:
        bad.append(f"--workers {cfg.workers} (use 0 for in-process, or a positive count)")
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
    if bad:
        raise BuildError("invalid setting(s): " + "; ".join(bad))


@contextlib.contextmanager
def build_lock(out: Path):
    """One build per output directory at a time: an exclusive ``flock`` on OUT/.build.lock,
    released by the kernel when the holder exits (a killed build leaves no stale lock)."""
    import fcntl

    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise BuildError(f"--out {out} exists and is not a directory; pass a directory") from None
    except OSError as exc:
        raise BuildError(f"cannot create --out {out}: {exc.strerror}; pass a writable directory") from None
    if not out.is_dir():
        raise BuildError(f"--out {out} exists and is not a directory; pass a directory")
    try:
        fh = open(out / ".build.lock", "a+")  # noqa: SIM115 - held for the whole build
    except OSError as exc:
        raise BuildError(f"cannot write in --out {out} ({exc.strerror}); pass a writable directory") from None
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.seek(0)
        holder = fh.read().strip() or "?"
        fh.close()
        raise BuildError(f"another build is running on --out {out} (pid {holder}); wait for it to finish "
                         "or use another --out") from None
    try:
        fh.seek(0)
        fh.truncate()
        fh.write(str(os.getpid()))
        fh.flush()
        yield
    finally:
        # A build that wrote nothing (bad input found late) leaves nothing behind.
        if [p.name for p in out.iterdir()] == [".build.lock"]:
            (out / ".build.lock").unlink(missing_ok=True)
            if created:
                with contextlib.suppress(OSError):
                    out.rmdir()
        fh.close()


def build(cfg: BuildConfig) -> BuildResult:
    """Run the whole build; returns the dataset directory. Raises BuildError on bad input."""
    t_start = time.perf_counter()
    _check_numbers(cfg)
    validated = _validate_inputs(cfg)
    raster = get_preset(cfg.raster, cfg.renderer)
    out = Path(cfg.out).resolve()
    with build_lock(out):  # nothing is written before the inputs are checked
        try:
            return _build_locked(cfg, validated, raster, t_start)
        except OSError as exc:
            if not is_write_error(exc):
                raise
            raise write_failed(exc, out) from None


def _datasets_of(out: Path, base_dir: Path) -> list[Path]:
    """The published ``ds-*`` directories whose files are hard links into ``base_dir``."""
    found = []
    rel = str(base_dir.relative_to(out))
    for d in sorted(out.glob("ds-*")):
        try:
            m = json.loads((d / "manifest.json").read_text())
            linked = m["config"]["base_cache"] == rel
        except Exception:  # unreadable manifest: it may be linked, name it too
            linked = d.is_dir()
        if linked:
            found.append(d)
    return found


@contextlib.contextmanager
def _cache_file(out: Path, base_dir: Path, *paths: Path):
    """Turn a corrupt (truncated, garbled) file of an earlier build's cache into one BuildError.

    The published dataset files are hard links to the cache copies, so the fix names both."""
    try:
        yield
    except BuildError:
        raise
    except OSError as exc:
        if is_write_error(exc):
            raise
        raise _corrupt(out, base_dir, paths, exc) from None
    except Exception as exc:  # JSONDecodeError, ArrowInvalid, numpy's EOF ValueError, a missing key
        raise _corrupt(out, base_dir, paths, exc) from None


def _corrupt(out: Path, base_dir: Path, paths: tuple[Path, ...], exc: BaseException) -> BuildError:
    names = " or ".join(str(p) for p in paths)
    dirs = [str(base_dir)] + [str(d) for d in _datasets_of(out, base_dir)]
    what = dirs[0] if len(dirs) == 1 else ", ".join(dirs[:-1]) + " and " + dirs[-1]
    return BuildError(
        f"{names} of an earlier build is unreadable ({format_exception(exc)}); delete {what} "
        f"and re-run the same command (it is rebuilt)"
    )


def _read_manifest(ds_dir: Path) -> dict:
    return read_dataset_manifest(ds_dir, f"delete {ds_dir} and re-run the same command (it is re-assembled "
                                         f"from {ds_dir.parent / 'cache'})")


def _build_locked(cfg: BuildConfig, validated, raster: RasterConfig, t_start: float) -> BuildResult:
    timings: dict[str, float] = {}
    dataroot, rules_dir, rules = validated
    identity = dataroot_identity(dataroot, cfg.version)
    pkl_sha = None
    if cfg.anchors_pkl:
        from pipeline.labelling.manifest import file_sha256

        if not Path(cfg.anchors_pkl).is_file():
            raise BuildError(f"--anchors-pkl {cfg.anchors_pkl} does not exist")
        pkl_sha = file_sha256(Path(cfg.anchors_pkl))
    out = Path(cfg.out).resolve()
    base_dir = out / "cache" / f"base-{_base_key(identity, cfg, raster, pkl_sha)}"

    if not (base_dir / "base.json").exists():
        try:
            nusc, helper = load_devkit(str(dataroot), cfg.version)
        except (AssertionError, FileNotFoundError, KeyError, TypeError, AttributeError, ValueError,
                UnicodeDecodeError) as exc:  # the devkit's way of saying a table is malformed
            from pipeline.labelling.inputs import diagnose_tables

            raise diagnose_tables(dataroot, cfg.version, exc) from None
        from pipeline.labelling.inputs import check_table_fields

        check_table_fields(dataroot, cfg.version, nusc)
        _build_base(cfg, nusc, helper, dataroot, base_dir, raster, timings)
        del nusc, helper
    else:
        with _cache_file(out, base_dir, base_dir / "base.json"):
            prev = json.loads((base_dir / "base.json").read_text())
            timings.update({k: 0.0 for k in prev.get("timings_s", {})})
        _say(cfg, f"reusing samples and anchors from {base_dir.relative_to(out)}")
    with _cache_file(out, base_dir, base_dir / "anchors.npy", base_dir / "anchors.json"):
        aset: AnchorSet = read_anchors(base_dir)
    with _cache_file(out, base_dir, base_dir / "samples.parquet"):
        samples = pq.read_table(base_dir / "samples.parquet")
    with _cache_file(out, base_dir, base_dir / "sample_failures.parquet"):  # read again when assembling
        pq.read_table(base_dir / "sample_failures.parquet")

    ds_id = dataset_id(identity, aset.sha256, [(r.id, r.sha256) for r in rules], raster.as_dict())
    ds_dir = out / ds_id
    if (ds_dir / "manifest.json").exists():
        _say(cfg, f"{ds_id} is already built")
        return BuildResult(ds_dir, ds_id, _read_manifest(ds_dir))

    pending, skipped, layout = _plan_chunks(samples, cfg, dataroot, rules_dir, base_dir, rules, raster)
    n_pending = sum(len(s.tokens) for s in pending)
    _say(cfg, f"{len(layout)} chunks: {len(pending)} to run ({n_pending} samples), {skipped} complete in the cache")
    t0 = time.perf_counter()
    task_times = {"t_raster": 0.0, "t_labels": 0.0, "t_cpu": 0.0}
    ready = {"t": t0}  # when every worker has its inputs loaded
    # The maps the pending samples need (a one-city build loads one city's maps).
    rows = np.concatenate([np.asarray(s.sample_idx, dtype=np.int64) for s in pending] or [np.zeros(0, np.int64)])
    locations = tuple(sorted(set(samples.column("location").take(rows).to_pylist())))
    if pending:

        with counting_progress("samples", enabled=not cfg.quiet) as prog:
            task = prog.add_task("labelling", total=n_pending)

            def on_ready() -> None:
                ready["t"] = time.perf_counter()

            def on_done(res: dict) -> None:
                ready["last"] = time.perf_counter()
                prog.advance(task, res["n"])
                task_times["t_raster"] += res["t_raster"]
                task_times["t_labels"] += res["t_labels"]
                task_times["t_cpu"] += res["t_cpu"]

            try:
                if cfg.workers == 0 and not cfg.scheduler:
                    _run_serial(pending, locations, on_done, on_ready)
                else:
                    _run_dask(pending, locations, cfg, on_done, on_ready)
            except BuildError:
                raise
            except Exception as exc:  # a whole task failed (per-sample errors never get here)
                from pipeline.rulekit.mapindex import MapFileError

                if is_write_error(exc):  # disk full, read-only: build() names the file and the fix
                    raise

                if isinstance(exc, MapFileError):  # an input problem: re-running would not help
                    raise BuildError(str(exc)) from None
                raise BuildError(
                    f"a labelling task failed ({format_exception(exc)}); finished chunks are kept in "
                    f"{base_dir}, re-run the same command to resume"
                ) from exc
    t_end = time.perf_counter()
    t_last = ready.get("last", t_end)
    wall = t_last - ready["t"]
    busy = task_times["t_raster"] + task_times["t_labels"]
    # Start-up: cluster, then every worker loading the devkit, maps, rules (warm_worker);
    # stop: closing the cluster after the last chunk.
    timings["workers_start"] = ready["t"] - t0
    timings["workers_stop"] = t_end - t_last
    # Chunk-stage wall time split in proportion to the workers' busy time in each stage.
    timings["rasters"] = wall * task_times["t_raster"] / busy if busy else 0.0
    timings["labels"] = wall * task_times["t_labels"] / busy if busy else 0.0
    # Summed over all workers: busy / (chunk wall x workers) is the parallel efficiency of the
    # chunk stage; busy - cpu is time a task thread waited for a core.
    timings["worker_busy"] = busy
    timings["worker_cpu"] = task_times["t_cpu"]

    manifest = _assemble(cfg, out, ds_dir, base_dir, samples, aset, rules, raster, identity, layout, timings, t_start)
    return BuildResult(ds_dir, ds_id, manifest, len(pending), skipped, timings)


def _assemble(cfg, out, ds_dir, base_dir, samples, aset, rules, raster, identity, layout, timings, t_start) -> dict:
    """Link the cache into a fresh dataset dir, write failures, then the manifest, then rename."""
    tmp = out / f".{ds_dir.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        return _assemble_into(tmp, cfg, out, ds_dir, base_dir, samples, aset, rules, raster, identity,
                              layout, timings, t_start)
    except BaseException:  # disk full, Ctrl-C: no half-assembled copy is left behind
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _assemble_into(tmp, cfg, out, ds_dir, base_dir, samples, aset, rules, raster, identity, layout, timings,
                   t_start) -> dict:
    """:func:`_assemble` in the hidden directory ``tmp``, renamed onto ``ds_dir`` at the end."""
    for name in ("anchors.npy", "anchors.json", "samples.parquet"):
        _link(base_dir / name, tmp / name)
    failures: list[Failure] = []
    with _cache_file(out, base_dir, base_dir / "sample_failures.parquet"):
        f_samples = pq.read_table(base_dir / "sample_failures.parquet").to_pylist()
        failures += [Failure(**f) for f in f_samples]
    label_rows: dict[str, int] = {}
    for split, shard, _n in layout:
        rp = raster_part(base_dir, split, shard)
        _link(rp, tmp / "rasters" / rp.name)
        failures += _marker_failures(rp)
        for r in rules:
            lp = label_part(base_dir, r.id, r.sha256, split, shard)
            _link(lp, tmp / labels_part_path(split, r.id, shard))
            label_rows[r.id] = label_rows.get(r.id, 0) + json.loads(marker_of(lp).read_text())["rows"]
            failures += _marker_failures(lp)
    _check_rule_failures(cfg, rules, failures, samples.num_rows, tmp, base_dir)
    _write_parquet_atomic(failures_table(failures), tmp / "failures.parquet")
    roles = samples.column("role").to_pylist()
    timings["total"] = time.perf_counter() - t_start
    manifest = {
        "schema_version": ARTIFACT_SCHEMA_VERSION,
        "dataset_id": ds_dir.name,
        "created_utc": utc_now(),
        "dataroot": cfg.dataroot,
        "version": cfg.version,
        "input_hashes": {"tables": identity["tables"], "maps": identity["maps"]},
        "anchors": {k: v for k, v in aset.meta().items()},
        "rules": [{"id": r.id, "sha256": r.sha256, "rule_set": r.rule_set} for r in rules],
        "rule_sets": _rule_sets(rules),
        "raster": raster.as_dict(),
        "counts": {
            "samples": {role: roles.count(role) for role in ("train", "val", "test")},
            "samples_by_split": {s: int(n) for s, n in _count(samples.column("split").to_pylist()).items()},
            "failures": len(failures),
            "failures_by_stage": _count([f.stage for f in failures]),
            "failures_by_rule": {r.id: sum(f.rule == r.id and f.stage in ("rule", "context") for f in failures)
                                 for r in rules},
            "label_rows": label_rows,
            "chunks": len(layout),
        },
        "timings_s": {k: round(v, 3) for k, v in timings.items()},
        "versions": library_versions(),
        "config": {
            "anchors_k": cfg.anchors_k, "anchors_pkl": cfg.anchors_pkl, "seed": cfg.seed,
            "chunk_size": cfg.chunk_size, "max_cover": cfg.max_cover, "standstill_anchor": cfg.standstill_anchor, "limit": cfg.limit, "workers": cfg.workers,
            "scheduler": cfg.scheduler, "rules_dir": cfg.rules_dir, "base_cache": str(base_dir.relative_to(out)),
        },
    }
    atomic_write_json(tmp / "manifest.json", manifest)
    if (ds_dir / "manifest.json").exists():  # published meanwhile: never replace a complete dataset
        shutil.rmtree(tmp)
        return _read_manifest(ds_dir)
    if ds_dir.exists():  # an incomplete earlier assembly (no manifest): replace it
        shutil.rmtree(ds_dir)
    os.replace(tmp, ds_dir)
    return manifest


def _check_rule_failures(cfg: BuildConfig, rules, failures: list[Failure], n_samples: int,
                         tmp: Path, base_dir: Path) -> None:
    """Stop before publishing when a rule failed on more than ``max_rule_failures`` of the
    samples: its missing labels would silently thin the training signal."""
    by_rule: dict[str, list[Failure]] = {}
    for f in failures:
        if f.rule and f.stage in ("rule", "context"):
            by_rule.setdefault(f.rule, []).append(f)
    bad = []
    for r in rules:
        fs = by_rule.get(r.id, [])
        if n_samples and len(fs) / n_samples > cfg.max_rule_failures:
            first = fs[0]
            bad.append(f"rule {r.id} failed on {len(fs)} of {n_samples} samples "
                       f"({len(fs) / n_samples:.1%}; first: {first.stage} {first.error_type}: "
                       f"{first.message[:160]})")
    if bad:
        shutil.rmtree(tmp, ignore_errors=True)
        raise BuildError(
            "; ".join(bad) + f" -- more than --max-rule-failures {cfg.max_rule_failures:.1%}. Nothing was "
            f"published; the finished chunks stay in {base_dir}. Fix the rule and re-approve it "
            "(`shift-rules pin <id> --reviewer NAME`), leave it out (--rules), or accept the gaps "
            "with a larger --max-rule-failures")


def _rule_sets(rules) -> dict[str, list[str]]:
    """{rule_set: [rule ids]} of the selected rules, the paper's sets first (RULE_SETS order)."""
    out: dict[str, list[str]] = {name: [] for name in RULE_SETS}
    for r in rules:
        out.setdefault(r.rule_set, []).append(r.id)
    return {name: ids for name, ids in out.items() if ids}


def _count(values: list[str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for v in values:
        out[v] = out.get(v, 0) + 1
    return out


def format_exception(exc: BaseException) -> str:
    return "".join(traceback.format_exception_only(type(exc), exc)).strip()
