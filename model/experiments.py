"""The paper's experiments as named protocols, run over seeds into Markdown tables.

`run_experiment("full", artifacts, out="results")` trains and evaluates every row of the
protocol for every seed, then writes `results/<name>/`:
- `table.md`: the paper-shaped table (mean ± sample std over seeds) + latency beside it;
- `results.json`: every per-seed metric; `configs/<row>.toml`: the resolved config per row;
- `runs/<row>/seed<k>/`: the run directories.
Stage-1 priors live in `results/priors/<hash>/`, shared by every row and experiment whose stage-1
settings are identical (cache key `model.train.stage1_key`: dataset id, seed, train city,
fraction, model architecture and head, stage-1 config), so e.g. SHIFT unified trains its prior
once per seed for `full`, `ablation` and the demo.

Protocols (paper Sec. IV-D):
- full (Table I): CoverNet, SNGP_U, SNGP with rules, SHIFT chained, SHIFT unified;
- reduced (Table II): SNGP_U, SNGP with rules, SHIFT unified at 50 % and 10 % of the train data;
- geo (Table III): Boston→Boston, Singapore→Singapore, Boston→Singapore, Singapore→Boston;
- ablation (Table IV): SHIFT unified / only stop / only drivability / no rules, SNGP_U.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from model.config import MODELS, ConfigError, dump_toml, load_config
from model.runtime import atomic_write_json, atomic_write_text

__all__ = ["PROTOCOLS", "Row", "Protocol", "format_table", "run_experiment"]

TABLE_METRICS = [("minADE_1", "minADE₁"), ("minADE_5", "minADE₅"), ("minFDE_1", "minFDE₁"),
                 ("NLL", "NLL"), ("ECE", "ECE"), ("RNK", "RNK"), ("viol_top1/all", "RuleViol₁")]


@dataclass(frozen=True)
class Row:
    group: str  # table section (region pair, data fraction) or "" for a flat table
    label: str
    model: str
    overrides: tuple[str, ...] = ()

    @property
    def slug(self) -> str:
        return re.sub(r"[^a-z0-9]+", "-", f"{self.group}-{self.label}".lower()).strip("-")


@dataclass(frozen=True)
class Protocol:
    name: str
    title: str
    rows: tuple[Row, ...]
    layout: str = "rows"  # rows: one line per row (groups as sections); pivot: groups as columns
    metrics: tuple[tuple[str, str], ...] = field(default_factory=lambda: tuple(TABLE_METRICS))


UNIFIED = ("stage1.mode=unified",)
CHAINED = ("stage1.mode=chained",)


def _geo(train: str, test: str) -> tuple[str, ...]:
    return (f"data.train_city={train}", f"data.test_city={test}")


PROTOCOLS: dict[str, Protocol] = {
    "full": Protocol("full", "Table I: full training data", (
        Row("", "CoverNet", "covernet"),
        Row("", "SNGP_U (without rules)", "sngp"),
        Row("", "SNGP (with rules)", "sngp-rules", UNIFIED),
        Row("", "SHIFT (chained prior)", "shift", CHAINED),
        Row("", "SHIFT (unified prior)", "shift", UNIFIED),
    )),
    "reduced": Protocol("reduced", "Table II: reduced training data", tuple(
        Row(f"{int(f * 100)}%", label, model, (f"data.fraction={f}", *UNIFIED))
        for f in (0.5, 0.1)
        for label, model in (("SNGP_U (without rules)", "sngp"), ("SNGP (with rules)", "sngp-rules"),
                             ("SHIFT (unified prior)", "shift"))
    ), layout="pivot", metrics=(("minADE_1", "minADE₁"), ("minADE_5", "minADE₅"),
                                ("minFDE_1", "minFDE₁"), ("NLL", "NLL"), ("RNK", "RNK"))),
    "geo": Protocol("geo", "Table III: geographic generalisation", tuple(
        Row(f"{a.title()} → {b.title()} ({'ID' if a == b else 'OoD'})", label, model,
            (*_geo(a, b), *UNIFIED))
        for a, b in (("boston", "boston"), ("singapore", "singapore"),
                     ("boston", "singapore"), ("singapore", "boston"))
        for label, model in (("SNGP_U (without rules)", "sngp"), ("SNGP (with rules)", "sngp-rules"),
                             ("SHIFT (unified prior)", "shift"))
    ), metrics=(("minADE_1", "minADE₁"), ("minADE_5", "minADE₅"), ("minFDE_1", "minFDE₁"),
                ("NLL", "NLL"), ("RNK", "RNK"), ("auroc_epistemic", "AUROC epi"),
                ("auroc_aleatoric", "AUROC ale"))),
    "ablation": Protocol("ablation", "Table IV: traffic-rule ablation", (
        Row("", "SHIFT (unified prior)", "shift", UNIFIED),
        Row("", "SHIFT (only stop rules)", "shift", (*UNIFIED, "stage1.rule_sets=stop")),
        Row("", "SHIFT (only drivability rule)", "shift", (*UNIFIED, "stage1.rule_sets=drivability")),
        Row("", "SHIFT (without traffic rules)", "shift-norules"),
        Row("", "SNGP_U (without rules)", "sngp"),
    )),
}


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    v = np.asarray([x for x in values if x is not None and not math.isnan(x)], dtype=np.float64)
    if v.size == 0:
        return math.nan, math.nan
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0


def _cell(values: Sequence[float]) -> str:
    m, s = _mean_std(values)
    if math.isnan(m):
        return "–"
    digits = 3 if abs(m) < 1 else 2
    return f"{m:.{digits}f} ± {s:.{digits}f}"


def _calibration_note(results: dict[str, list[dict[str, Any]]]) -> str:
    """Say so when NLL/ECE were computed after a validation-fitted temperature (model.calibration)."""
    temps = [m["posthoc_temperature"] for runs in results.values() for m in runs if "posthoc_temperature" in m]
    if not temps:
        return ""
    return (f" NLL and ECE after a post-hoc temperature fitted on validation NLL for every model alike "
            f"(T in [{min(temps):.2f}, {max(temps):.2f}]; uncalibrated values are NLL_raw / ECE_raw in "
            "results.json); rankings, hence minADE/minFDE/RNK, are unaffected.")


def format_table(protocol: Protocol, results: dict[str, list[dict[str, Any]]], seeds: Sequence[int]) -> str:
    """Markdown table (mean ± std over seeds) shaped like the paper's."""
    cols = list(protocol.metrics)
    lines = [f"### {protocol.title}", "",
             f"mean ± sample std over {len(seeds)} seed(s) ({', '.join(map(str, seeds))}); lower is "
             "better except AUROC." + _calibration_note(results), ""]
    if protocol.layout == "pivot":
        groups = list(dict.fromkeys(r.group for r in protocol.rows))
        labels = list(dict.fromkeys(r.label for r in protocol.rows))
        lines.append("| Model | " + " | ".join(f"{name} {g}" for _, name in cols for g in groups) + " |")
        lines.append("|---|" + "---|" * (len(cols) * len(groups)))
        for label in labels:
            cells = []
            for key, _ in cols:
                for g in groups:
                    row = next(r for r in protocol.rows if r.label == label and r.group == g)
                    cells.append(_cell([m.get(key, math.nan) for m in results.get(row.slug, [])]))
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
    else:
        grouped = any(r.group for r in protocol.rows)
        head = (["Region pair"] if grouped else []) + ["Model"] + [name for _, name in cols]
        lines.append("| " + " | ".join(head) + " |")
        lines.append("|" + "---|" * len(head))
        last = None
        for r in protocol.rows:
            cells = [_cell([m.get(key, math.nan) for m in results.get(r.slug, [])]) for key, _ in cols]
            prefix = ([r.group if r.group != last else ""] if grouped else [])
            last = r.group
            lines.append("| " + " | ".join([*prefix, r.label, *cells]) + " |")
    return "\n".join(lines) + "\n"


def _latency_lines(protocol: Protocol, results: dict[str, list[dict[str, Any]]]) -> str:
    """Per-sample latency per model (SHIFT vs CoverNet first), beside the table."""
    by_model: dict[str, list[float]] = {}
    for r in protocol.rows:
        for m in results.get(r.slug, []):
            by_model.setdefault(r.model, []).append(m.get("latency_ms_per_sample", math.nan))
    if not by_model:
        return ""
    order = [m for m in ("shift", "covernet") if m in by_model] + \
        [m for m in by_model if m not in ("shift", "covernet")]
    lines = ["", "**Prediction latency** (median single-sample forward pass, ms; mean ± std over runs):",
             "", "| model | latency (ms/sample) |", "|---|---|"]
    lines += [f"| {m} | {_cell(by_model[m])} |" for m in order]
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class _Job:
    row: Row
    seed: int
    cfg: Any  # model.config.Config
    run_dir: Path


def _stage1_job(cfg, prior_dir: Path) -> float:
    from model.train import run_stage1

    t0 = time.perf_counter()
    run_stage1(cfg, prior_dir, resume=True)
    return time.perf_counter() - t0


def _stage2_job(cfg, run_dir: Path, prior_cache: Path, resume: bool) -> tuple[dict[str, Any], float]:
    from model.evaluate import evaluate_run
    from model.train import run_full

    t0 = time.perf_counter()
    run_full(cfg, run_dir, resume=resume, prior_cache=prior_cache)
    return evaluate_run(run_dir), time.perf_counter() - t0


def _map(fn, args: list[tuple], jobs: int):
    """Results of fn(*a) for a in args, in order; `jobs` > 1 runs them in spawned processes
    (one single-threaded training per core beats one two-threaded training on 2 cores)."""
    if jobs <= 1 or len(args) <= 1:
        yield from (fn(*a) for a in args)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(fn, *a) for a in args]
        for f in futures:
            yield f.result()


def run_experiment(name: str, artifacts: str, *, out: Path = Path("results"), seeds: Sequence[int] = range(5),
                   preset: str = "cpu-small", overrides: Sequence[str] = (), resume: bool = True,
                   rows: Sequence[str] | None = None, jobs: int = 1,
                   log: Callable[[str], None] = print) -> Path:
    """Run protocol `name` over `seeds`; returns the path of its table.md.

    Finished runs are reused (`resume`). Stage-1 priors are trained first, once per distinct
    `stage1_key`, then every stage-2 run + evaluation; with `jobs` > 1 both phases run in
    parallel processes. Results do not depend on `jobs` (every run is seeded on its own).
    With `jobs` > 1 latency is re-measured at the end in this process, one model at a time,
    so parallel jobs do not distort it.
    """
    from model.evaluate import measure_run_latency
    from model.train import (
        identity_mismatch,
        open_artifacts,
        run_identity,
        stage1_identity,
        stage1_key,
    )

    if name not in PROTOCOLS:
        raise ConfigError(f"unknown experiment {name!r}; choose one of {', '.join(PROTOCOLS)}")
    protocol = PROTOCOLS[name]
    selected = [r for r in protocol.rows if rows is None or r.slug in rows or r.model in rows]
    if not selected:
        raise ConfigError(f"--rows matches no row of {name}; rows: {', '.join(r.slug for r in protocol.rows)}")
    root, prior_cache = Path(out) / name, Path(out) / "priors"
    t_start = time.perf_counter()
    todo: list[_Job] = []
    for row in selected:
        if row.model not in MODELS:
            raise ConfigError(f"protocol {name}: unknown model {row.model}")
        for seed in seeds:
            cfg = load_config(preset, [*overrides, *row.overrides, f"model.name={row.model}",
                                       f"run.seed={seed}", f"data.artifacts={artifacts}"])
            if seed == seeds[0]:
                atomic_write_text(root / "configs" / f"{row.slug}.toml", dump_toml(cfg))
            todo.append(_Job(row, seed, cfg, root / "runs" / row.slug / f"seed{seed}"))
    manifest = open_artifacts(todo[0].cfg)

    def drop_if_stale(run_dir: Path, identity: dict[str, Any], what: str) -> None:
        why = identity_mismatch(run_dir, identity)
        if why:
            log(f"[{name}] {what} in {run_dir} differs ({why}); training it again")
            shutil.rmtree(run_dir)

    if resume:  # a recorded run of another identity (new artifacts, changed preset) is stale
        for j in todo:
            drop_if_stale(j.run_dir, run_identity(j.cfg, manifest), f"{j.row.label} seed {j.seed}: the run")
    pending = [j for j in todo if not (resume and (j.run_dir / "eval" / "metrics.json").exists())]
    priors: dict[str, Any] = {}
    for j in pending:
        if j.cfg.model.uses_prior:
            priors.setdefault(stage1_key(j.cfg, manifest), j.cfg)
    for key, c in priors.items():  # cached priors are reused even with --fresh: drop stale ones
        drop_if_stale(prior_cache / key, stage1_identity(c, manifest), f"prior {key}")
    if priors:
        log(f"[{name}] stage 1: {len(priors)} distinct prior(s), {jobs} job(s)")
    for key, dt in zip(priors, _map(_stage1_job, [(c, prior_cache / k) for k, c in priors.items()], jobs),
                       strict=True):
        log(f"[{name}] prior {key} ready ({dt:.1f}s)")

    done: dict[Path, dict[str, Any]] = {}
    for j in todo:
        if j not in pending:
            done[j.run_dir] = json.loads((j.run_dir / "eval" / "metrics.json").read_text())
    outs = _map(_stage2_job, [(j.cfg, j.run_dir, prior_cache, resume) for j in pending], jobs)
    for j, (metrics, dt) in zip(pending, outs, strict=True):
        done[j.run_dir] = metrics
        log(f"[{name}] {j.row.label} {j.row.group} seed {j.seed}: minADE_1={metrics['minADE_1']:.3f} "
            f"NLL={metrics['NLL']:.3f} ECE={metrics['ECE']:.3f} ({dt:.1f}s)")
    results: dict[str, list[dict[str, Any]]] = {}
    for j in todo:
        metrics = dict(done[j.run_dir])
        if jobs > 1:  # measured under parallel load: measure again, alone
            metrics.update(measure_run_latency(j.run_dir))
        results.setdefault(j.row.slug, []).append(metrics)

    table = format_table(protocol, results, list(seeds)) + _latency_lines(protocol, results)
    elapsed = time.perf_counter() - t_start
    table += f"\nPreset `{preset}`, artifacts `{artifacts}`, {jobs} parallel job(s); wall time {elapsed:.0f} s.\n"
    atomic_write_text(root / "table.md", table)
    atomic_write_json(root / "results.json", {
        "protocol": name, "preset": preset, "seeds": list(seeds), "artifacts": artifacts,
        "overrides": list(overrides), "wall_time_s": elapsed, "jobs": jobs,
        "rows": [{"slug": r.slug, "group": r.group, "label": r.label, "model": r.model,
                  "overrides": list(r.overrides), "per_seed": results.get(r.slug, [])} for r in selected],
    })
    return root / "table.md"
