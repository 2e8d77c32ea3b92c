"""Publishing a dataset: the cache's parts linked into a hidden directory, failures.parquet, the
rule-failure check, manifest.json last, then one rename onto ``<out>/<dataset_id>/``."""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.labelling.anchors import AnchorSet
from pipeline.labelling.cache import (
    cache_file,
    label_part,
    link,
    marker_failures,
    marker_rows,
    raster_part,
    write_parquet_atomic,
)
from pipeline.labelling.manifest import (
    BuildError,
    atomic_write_json,
    library_versions,
    read_dataset_manifest,
    utc_now,
)
from pipeline.labelling.plan import BuildConfig
from pipeline.labelling.raster_config import RasterConfig
from pipeline.labelling.samples import Failure, failures_table
from pipeline.labelling.schema import ARTIFACT_SCHEMA_VERSION, labels_part_path
from pipeline.rulekit.rule_sets import group_rule_ids


@dataclass
class AssemblyInputs:
    """Everything the published dataset is made of."""

    cfg: BuildConfig
    out: Path  # the resolved --out
    ds_dir: Path  # <out>/<dataset_id>, published by rename
    base_dir: Path  # the cache base whose parts are linked
    samples: pa.Table  # samples.parquet as read back
    aset: AnchorSet
    rules: list  # the selected rules (pipeline.rulekit.loader), in order
    raster: RasterConfig
    identity: dict  # pipeline.labelling.manifest.dataroot_identity
    layout: list[tuple[str, int, int]]  # (split, shard, rows) of every chunk
    timings: dict[str, float]  # the build's stage timings; "total" is added here
    t_start: float  # time.perf_counter() when the build started


def read_manifest(ds_dir: Path, rules: list | None = None) -> dict:
    """The manifest of a published dataset, with the fix for a broken one. With ``rules`` (the
    selected rules of this build), a manifest whose ``rule_sets`` differ from
    :func:`~pipeline.rulekit.rule_sets.group_rule_ids` of them is refused: the dataset id covers
    the rules' code, not their sets, so a rule re-pinned into another set (same bytes) would
    otherwise keep training on its old set."""
    fix = f"delete {ds_dir} and re-run the same command (it is re-assembled from {ds_dir.parent / 'cache'})"
    manifest = read_dataset_manifest(ds_dir, fix)
    if rules is not None and manifest.get("rule_sets") != group_rule_ids(rules):
        was = {r.get("id"): r.get("rule_set") for r in manifest.get("rules", []) if isinstance(r, dict)}
        moved = [f"{r.id} {was.get(r.id)!r} -> {r.rule_set!r}" for r in rules if was.get(r.id) != r.rule_set]
        raise BuildError(f"{ds_dir} was published with other rule sets than the rules now have "
                         f"({', '.join(moved) or 'the grouping differs'}); the labels are the same, only "
                         f"manifest.json is stale: {fix}; no rule is relabelled")
    return manifest


def assemble(inp: AssemblyInputs) -> dict:
    """Link the cache into a fresh dataset dir, write failures, then the manifest, then rename."""
    tmp = inp.out / f".{inp.ds_dir.name}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        return _assemble_into(tmp, inp)
    except BaseException:  # disk full, Ctrl-C: no half-assembled copy is left behind
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _assemble_into(tmp: Path, inp: AssemblyInputs) -> dict:
    """:func:`assemble` in the hidden directory ``tmp``, renamed onto ``ds_dir`` at the end."""
    cfg, out, ds_dir, base_dir, samples, rules = inp.cfg, inp.out, inp.ds_dir, inp.base_dir, inp.samples, inp.rules
    for name in ("anchors.npy", "anchors.json", "samples.parquet"):
        link(base_dir / name, tmp / name)
    failures: list[Failure] = []
    with cache_file(out, base_dir, base_dir / "sample_failures.parquet"):
        f_samples = pq.read_table(base_dir / "sample_failures.parquet").to_pylist()
        failures += [Failure(**f) for f in f_samples]
    label_rows: dict[str, int] = {}
    for split, shard, _n in inp.layout:
        rp = raster_part(base_dir, split, shard)
        link(rp, tmp / "rasters" / rp.name)
        failures += marker_failures(rp)
        for r in rules:
            lp = label_part(base_dir, r.id, r.sha256, split, shard)
            link(lp, tmp / labels_part_path(split, r.id, shard))
            label_rows[r.id] = label_rows.get(r.id, 0) + marker_rows(lp)
            failures += marker_failures(lp)
    _check_rule_failures(cfg, rules, failures, samples.num_rows, tmp, base_dir)
    write_parquet_atomic(failures_table(failures), tmp / "failures.parquet")
    roles = samples.column("role").to_pylist()
    timings = inp.timings
    timings["total"] = time.perf_counter() - inp.t_start
    manifest = {
        "schema_version": ARTIFACT_SCHEMA_VERSION,
        "dataset_id": ds_dir.name,
        "created_utc": utc_now(),
        "dataroot": cfg.dataroot,
        "version": cfg.version,
        "input_hashes": {"tables": inp.identity["tables"], "maps": inp.identity["maps"]},
        "anchors": {k: v for k, v in inp.aset.meta().items()},
        "rules": [{"id": r.id, "sha256": r.sha256, "rule_set": r.rule_set} for r in rules],
        "rule_sets": group_rule_ids(rules),  # the known sets first (pipeline.rulekit.rule_sets)
        "raster": inp.raster.as_dict(),
        "counts": {
            "samples": {role: roles.count(role) for role in ("train", "val", "test")},
            "samples_by_split": {s: int(n) for s, n in _count(samples.column("split").to_pylist()).items()},
            "failures": len(failures),
            "failures_by_stage": _count([f.stage for f in failures]),
            "failures_by_rule": {r.id: sum(f.rule == r.id and f.stage in ("rule", "context") for f in failures)
                                 for r in rules},
            "label_rows": label_rows,
            "chunks": len(inp.layout),
        },
        "timings_s": {k: round(v, 3) for k, v in timings.items()},
        "versions": library_versions(),
        "config": {
            "anchors_k": cfg.anchors_k, "anchors_pkl": cfg.anchors_pkl, "seed": cfg.seed,
            "chunk_size": cfg.chunk_size, "max_cover": cfg.max_cover, "standstill_anchor": cfg.standstill_anchor, "limit": cfg.limit, "workers": cfg.workers,
            "scheduler": cfg.scheduler or (f"file:{cfg.scheduler_file}" if cfg.scheduler_file else None), "rules_dir": cfg.rules_dir, "base_cache": str(base_dir.relative_to(out)),
        },
    }
    atomic_write_json(tmp / "manifest.json", manifest)
    if (ds_dir / "manifest.json").exists():  # published meanwhile: never replace a complete dataset
        shutil.rmtree(tmp)
        return read_manifest(ds_dir)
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


def _count(values: list[str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for v in values:
        out[v] = out.get(v, 0) + 1
    return out
