"""The `shift-label build` job: samples, anchors, rasters and rule labels on dask.distributed.

Layout and caching (the design behind resume and "a changed rule re-labels only that rule"):

    <out>/cache/base-<base_key>/            everything that depends only on the *base*
        base.json                             (plan.base_key): the dataroot identity, the anchor
        samples.parquet, anchors.npy/.json    config (K, pkl, seed, max_cover, standstill), the
        sample_failures.parquet               raster config, the chunk size, --limit, --seed and
                                              the schema version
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
devkit, the map indexes, the rules and the rasterizer once (``worker_state``) and writes its own
files, so nothing but small summaries travels back to the client. Before any chunk is queued,
``warm_worker`` runs once on every connected worker: a worker that cannot read the inputs stops
the build with one error naming it, and the manifest's timings separate that start-up
(``workers_start``) and the cluster's close (``workers_stop``) from the chunk stage
(``rasters`` + ``labels``, with the workers' summed task wall and CPU time beside it).

The parts, in the order a build runs them:

    plan.py       BuildConfig, its validation, the base key, the chunk plan (ChunkSpecs)
    base.py       samples.parquet and the anchors of a new base
    cache.py      the cache layout, the markers, the atomic part writers, the --out lock
    worker.py     WorkerState, warm_worker and run_chunk (what runs on a worker)
    executor.py   serial / Dask LocalCluster / external scheduler behind one interface
    assembly.py   the published dataset directory and its manifest
    job.py        this module: build(), which strings them together
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from pipeline.devkit import load_devkit
from pipeline.labelling.anchors import AnchorSet, read_anchors
from pipeline.labelling.assembly import AssemblyInputs, assemble, read_manifest
from pipeline.labelling.base import build_base
from pipeline.labelling.cache import (
    base_dir_of,
    build_lock,
    cache_file,
    label_part,
    marker_of,
    raster_part,
    rule_cache_dir,
)
from pipeline.labelling.cache import write_npy_atomic as _write_npy_atomic  # noqa: F401 (a test hook)
from pipeline.labelling.executor import _drop_heartbeat_error, make_executor  # noqa: F401 (a test hook)
from pipeline.labelling.executor import warm_workers as _warm_workers  # noqa: F401 (a test hook)
from pipeline.labelling.manifest import (
    BuildError,
    dataroot_identity,
    dataset_id,
    format_exception,
    is_write_error,
    write_failed,
)
from pipeline.labelling.plan import (
    DEFAULT_CHUNK_SIZE,
    BuildConfig,
    ValidatedInputs,
    base_key,
    check_numbers,
    content_settings,
    default_rules_dir,
    plan_chunks,
    validate_inputs,
)
from pipeline.labelling.raster_config import RasterConfig, get_preset
from pipeline.labelling.worker import (  # noqa: F401 (_WORKER_STATE: a test hook)
    _WORKER_STATE,
    ChunkSpec,
    WorkerState,
    close_rule_processes,
    labels_table,
    run_chunk,
    warm_worker,
)
from pipeline.progress import counting_progress

# The names other modules and the tests import from here (the parts' homes are above); the
# underscored test hooks keep the names they had when everything lived in this module.
__all__ = [
    "DEFAULT_CHUNK_SIZE", "BuildConfig", "BuildError", "BuildResult", "ChunkSpec", "WorkerState", "build",
    "build_lock", "close_rule_processes", "default_rules_dir", "label_part", "labels_table",
    "marker_of", "raster_part", "rule_cache_dir", "run_chunk", "warm_worker",
]


@dataclass
class BuildResult:
    dataset_dir: Path
    dataset_id: str
    manifest: dict
    chunks_run: int = 0
    chunks_skipped: int = 0
    timings: dict = field(default_factory=dict)


def _say(cfg: BuildConfig, msg: str) -> None:
    if not cfg.quiet:
        from rich.console import Console

        Console(stderr=True).print(msg, highlight=False)


def build(cfg: BuildConfig) -> BuildResult:
    """Run the whole build; returns a :class:`BuildResult` (the dataset directory, its id, its
    manifest, the chunks run and skipped). Raises BuildError on bad input."""
    t_start = time.perf_counter()
    check_numbers(cfg)
    validated = validate_inputs(cfg)
    raster = get_preset(cfg.raster, cfg.renderer)
    out = Path(cfg.out).resolve()
    with build_lock(out):  # nothing is written before the inputs are checked
        try:
            return _build_locked(cfg, validated, raster, t_start)
        except OSError as exc:
            if not is_write_error(exc):
                raise
            raise write_failed(exc, out) from None


def _build_locked(cfg: BuildConfig, validated: ValidatedInputs, raster: RasterConfig, t_start: float) -> BuildResult:
    timings: dict[str, float] = {}
    dataroot, rules_dir, rules = validated
    identity = dataroot_identity(dataroot, cfg.version)
    pkl_sha = None
    if cfg.anchors_pkl:
        from pipeline.hashing import file_sha256

        if not Path(cfg.anchors_pkl).is_file():
            raise BuildError(f"--anchors-pkl {cfg.anchors_pkl} does not exist")
        pkl_sha = file_sha256(Path(cfg.anchors_pkl))
    out = Path(cfg.out).resolve()
    base_dir = base_dir_of(out, base_key(identity, cfg, raster, pkl_sha))

    if not (base_dir / "base.json").exists():
        try:
            nusc, helper = load_devkit(str(dataroot), cfg.version)
        except (AssertionError, FileNotFoundError, KeyError, TypeError, AttributeError, ValueError,
                UnicodeDecodeError) as exc:  # the devkit's way of saying a table is malformed
            from pipeline.labelling.inputs import diagnose_tables

            raise diagnose_tables(dataroot, cfg.version, exc) from None
        from pipeline.labelling.inputs import check_table_fields

        check_table_fields(dataroot, cfg.version, nusc)
        build_base(cfg, nusc, helper, dataroot, base_dir, raster, timings)
        del nusc, helper
    else:
        with cache_file(out, base_dir, base_dir / "base.json"):
            prev = json.loads((base_dir / "base.json").read_text())
            timings.update({k: 0.0 for k in prev.get("timings_s", {})})
        _say(cfg, f"reusing samples and anchors from {base_dir.relative_to(out)}")
    with cache_file(out, base_dir, base_dir / "anchors.npy", base_dir / "anchors.json"):
        aset: AnchorSet = read_anchors(base_dir)
    with cache_file(out, base_dir, base_dir / "samples.parquet"):
        samples = pq.read_table(base_dir / "samples.parquet")
    with cache_file(out, base_dir, base_dir / "sample_failures.parquet"):  # read again when assembling
        pq.read_table(base_dir / "sample_failures.parquet")

    ds_id = dataset_id(identity, aset.sha256, [(r.id, r.sha256) for r in rules], raster.as_dict(),
                       content_settings(cfg, pkl_sha))
    ds_dir = out / ds_id
    if (ds_dir / "manifest.json").exists():
        published = read_manifest(ds_dir, rules)  # refused if a rule has changed its set since
        _say(cfg, f"{ds_id} is already built")
        return BuildResult(ds_dir, ds_id, published)

    pending, skipped, layout = plan_chunks(samples, cfg, dataroot, rules_dir, base_dir, rules, raster)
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
                executor = make_executor(cfg.workers, cfg.scheduler, say=lambda msg: _say(cfg, msg),
                                         scheduler_file=cfg.scheduler_file)
                # run_chunk is looked up in this module at call time (tests patch job.run_chunk)
                executor.run(pending, locations, on_done, on_ready, task=run_chunk)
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

    manifest = assemble(AssemblyInputs(cfg, out, ds_dir, base_dir, samples, aset, rules, raster, identity, layout,
                                       timings, t_start))
    return BuildResult(ds_dir, ds_id, manifest, len(pending), skipped, timings)
