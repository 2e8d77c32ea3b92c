"""The base of a build, computed once per base key: samples.parquet (the samples table, with each
sample's raster shard and row), the anchors, the sample failures and base.json."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pyarrow as pa

from pipeline.labelling.anchors import (
    closest_anchor,
    cover_exactly_k,
    load_anchor_pkl,
    save_anchors,
)
from pipeline.labelling.cache import write_parquet_atomic
from pipeline.labelling.manifest import BuildError, atomic_write_json, utc_now
from pipeline.labelling.plan import BuildConfig
from pipeline.labelling.raster_config import RasterConfig
from pipeline.labelling.samples import VERSION_SPLITS, collect_samples, failures_table
from pipeline.labelling.schema import SAMPLES_SCHEMA, raster_file_name


def build_base(cfg: BuildConfig, nusc, helper, dataroot: Path, base_dir: Path, raster: RasterConfig, timings: dict) -> None:
    """samples.parquet + anchors + sample failures of the base (computed in memory, then written)."""
    from pipeline.labelling.samples import split_tokens
    from pipeline.progress import counting_progress

    t0 = time.perf_counter()
    n_tokens = len(split_tokens(str(dataroot), cfg.version, cfg.limit))
    with counting_progress("samples", enabled=not cfg.quiet) as prog:  # on stderr, like every bar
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
    write_parquet_atomic(failures_table(failures), base_dir / "sample_failures.parquet")
    write_parquet_atomic(table, base_dir / "samples.parquet")
    atomic_write_json(base_dir / "base.json", {"created_utc": utc_now(), "timings_s": dict(timings), "rows": n})
