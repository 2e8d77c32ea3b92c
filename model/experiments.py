"""The paper's experiments as named protocols, run over seeds into Markdown tables.

`run_experiment("full", artifacts, out="results")` trains and evaluates every row of the
protocol for every seed, then writes `results/<name>/`:
- `table.md`: the paper-shaped table (mean ± sample std over seeds), the paired differences of
  every model against the group's SNGP_U with 95 % intervals over seeds and over test scenes
  (`model.stats`) and the difference they can resolve, rule-violation mass per rule (all samples
  and the samples where the rule is active), the stage-1 priors' quality on the validation rule
  labels, the calibration breakdown (ECE raw / after T per standstill / moving / city), latency;
- `paired_differences.png`, `reliability.png`: the intervals, and the reliability of every row
  (pooled over seeds) before and after the post-hoc temperature;
- `results.json`: every per-seed metric; `stats.json`: every interval (and ``calibration``: the
  breakdown's means over seeds per row); `configs/<run>.toml`:
  the resolved config of each trained row;
- `runs/<run>/seed<k>/`: the run directories (`eval/per_sample.parquet` feeds the statistics).
`run_all(...)` (`shift-train experiment all`) runs the four protocols and writes
`results/index.md` with the wall time of each.

Stage-1 priors live in `results/priors/<hash>/`, shared by every row and experiment whose stage-1
settings are identical (cache key `model.training.identity.stage1_key`: dataset id, seed, train city,
fraction, model architecture and head, stage-1 config), so e.g. SHIFT unified trains its prior
once per seed for `full`, `ablation` and the demo. A stage-2 run whose identity (config +
dataset id) matches a finished run of another experiment under the same `out` is copied, not
retrained (SNGP_U and SHIFT unified of `ablation` are those of `full`).

Protocols (paper Sec. IV-D):
- full (Table I): CoverNet, SNGP_U, SNGP with rules, SHIFT chained, SHIFT unified;
- reduced (Table II): SNGP_U, SNGP with rules, SHIFT unified at 50 % and 10 % of the train data;
- geo (Table III): trained on Boston or on Singapore, each evaluated on both cities' test samples
  (Boston→Boston, Singapore→Singapore, Boston→Singapore, Singapore→Boston: one trained model
  serves its ID and its OoD row); the epistemic/aleatoric AUROC separates the other city's test
  samples from the training city's;
- ablation (Table IV): SHIFT unified / only stop / only drivability / no rules, SNGP_U.

This module defines the protocols and runs them; what is computed and written from the finished
runs (per-seed row metrics, paired statistics, tables, figures) is ``model.experiment_report``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from model.config import MODELS, ConfigError, dump_toml, load_config
from model.experiment_report import (  # DIFF_METRICS, SIZING_METRIC: re-exported (__all__)
    DIFF_METRICS,
    SIZING_METRIC,
    format_table,
    latency_lines,
    paired_stats,
    row_columns,
    row_metrics,
    write_figures,
)
from model.runtime import atomic_write_json, atomic_write_text, tmp_beside

__all__ = ["DIFF_METRICS", "EXPERIMENTS", "PROTOCOLS", "Row", "Protocol", "SIZING_METRIC", "format_table",
           "paired_stats", "row_metrics", "run_all", "run_experiment", "write_index"]

TABLE_METRICS = (("minADE_1", "minADE₁"), ("minADE_5", "minADE₅"), ("minFDE_1", "minFDE₁"),
                 ("NLL_raw", "NLL raw"), ("NLL", "NLL (T)"), ("ECE_raw", "ECE raw"), ("ECE", "ECE (T)"),
                 ("ECE_motionT", "ECE (T/motion)"), ("RNK", "RNK"), ("viol_top1/all", "RuleViol₁"))
REFERENCE = "sngp"  # SNGP_U: every row is compared with the SNGP_U row of its group


@dataclass(frozen=True)
class Row:
    group: str  # table section (region pair, data fraction) or "" for a flat table
    label: str
    model: str
    overrides: tuple[str, ...] = ()
    test_city: str = ""  # table metrics on this city's test samples only ("" = all)
    run: str = ""  # run directory name; rows naming the same run share one trained model

    @property
    def slug(self) -> str:
        return _slug(f"{self.group}-{self.label}")

    @property
    def run_slug(self) -> str:
        return self.run or self.slug


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")


@dataclass(frozen=True)
class Protocol:
    name: str
    title: str
    rows: tuple[Row, ...]
    layout: str = "rows"  # rows: one line per row (groups as sections); pivot: groups as columns
    metrics: tuple[tuple[str, str], ...] = field(default_factory=lambda: TABLE_METRICS)
    reference: str = REFERENCE


UNIFIED = ("stage1.mode=unified",)
CHAINED = ("stage1.mode=chained",)
_TRIO = (("SNGP_U (without rules)", "sngp"), ("SNGP (with rules)", "sngp-rules"), ("SHIFT (unified prior)", "shift"))


def _geo_rows() -> tuple[Row, ...]:
    rows = []
    for a, b in (("boston", "boston"), ("singapore", "singapore"), ("boston", "singapore"), ("singapore", "boston")):
        for label, model in _TRIO:
            rows.append(Row(f"{a.title()} → {b.title()} ({'ID' if a == b else 'OoD'})", label, model,
                            (f"data.train_city={a}", *UNIFIED), test_city=b, run=_slug(f"train-{a}-{label}")))
    return tuple(rows)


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
        for f in (0.5, 0.1) for label, model in _TRIO
    ), layout="pivot"),
    "geo": Protocol("geo", "Table III: geographic generalisation", _geo_rows(), metrics=(
        *TABLE_METRICS, ("auroc_epistemic", "AUROC epi"), ("auroc_aleatoric", "AUROC ale"))),
    "ablation": Protocol("ablation", "Table IV: traffic-rule ablation", (
        Row("", "SHIFT (unified prior)", "shift", UNIFIED),
        Row("", "SHIFT (only stop rules)", "shift", (*UNIFIED, "stage1.rule_sets=stop")),
        Row("", "SHIFT (only drivability rule)", "shift", (*UNIFIED, "stage1.rule_sets=drivability")),
        Row("", "SHIFT (without traffic rules)", "shift-norules"),
        Row("", "SNGP_U (without rules)", "sngp"),
    )),
}
#: What `shift-train experiment all` runs, in order.
EXPERIMENTS = ("full", "reduced", "geo", "ablation")


# ----------------------------------------------------------------------------- running

@dataclass(frozen=True)
class _Job:
    rows: tuple[Row, ...]
    seed: int
    cfg: Any  # model.config.Config
    run_dir: Path


def _timed(path: Path, t0: float, c0: float, **extra: float) -> dict[str, float]:
    """Wall and CPU seconds of a job (this process only: one single-threaded run per job), also
    written to PATH/timing.json; CPU time is what a run costs whatever else loads the machine."""
    timing = {"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0, **extra}
    atomic_write_json(path / "timing.json", timing)
    return timing


def _stage1_job(cfg, prior_dir: Path) -> dict[str, float]:
    from model.training.stage1 import run_stage1

    t0, c0 = time.perf_counter(), time.process_time()
    run_stage1(cfg, prior_dir, resume=True)
    return _timed(prior_dir, t0, c0)


def _stage2_job(cfg, run_dir: Path, prior_cache: Path, resume: bool, eval_seed: int,
                figures: bool) -> tuple[dict[str, Any], dict]:
    """Train and evaluate one run; ``figures``: its BEV figures too (the first seed of a row only:
    the others would repeat them, and choosing them costs a pass of the prior over the test role)."""
    from model.evaluate import evaluate_run
    from model.training.full import run_full

    t0, c0 = time.perf_counter(), time.process_time()
    run_full(cfg, run_dir, resume=resume, prior_cache=prior_cache)
    t1, c1 = time.perf_counter(), time.process_time()
    metrics = evaluate_run(run_dir, seed=eval_seed, n_qualitative=None if figures else 0)
    return metrics, _timed(run_dir, t0, c0, eval_wall_s=time.perf_counter() - t1, eval_cpu_s=time.process_time() - c1)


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


def _evaluated(run_dir: Path, eval_seed: int) -> dict[str, Any] | None:
    """The metrics of a finished evaluation with per-sample arrays at this evaluation seed, else None."""
    path = run_dir / "eval" / "metrics.json"
    if not path.exists() or not (run_dir / "eval" / "per_sample.parquet").exists():
        return None
    try:
        metrics = json.loads(path.read_text())
    except json.JSONDecodeError:
        return None
    return metrics if metrics.get("eval_seed") == eval_seed else None


COPYING_SUFFIX, REPLACED_SUFFIX = ".copying", ".replaced"


def _copy_twin(run_dir: Path, identity: dict[str, Any], out: Path, eval_seed: int, log, name: str) -> bool:
    """Copy a finished run of the same identity from another experiment under `out`.

    The copy goes to a hidden sibling (``.<name>.<random>.copying``) and is renamed into place only
    when complete (an unfinished run already there is renamed aside first and removed after), so
    a copy killed midway never leaves `run_dir` looking finished to :func:`_evaluated`; the next
    run copies again (and removes such leftovers)."""
    for meta in sorted(out.glob(f"*/runs/*/{run_dir.name}/run.json")):
        twin = meta.parent
        if twin == run_dir or _evaluated(twin, eval_seed) is None:
            continue
        try:
            if json.loads(meta.read_text()).get("identity") != identity:
                continue
        except json.JSONDecodeError:
            continue
        _remove_copy_leftovers(run_dir)
        tmp = tmp_beside(run_dir, COPYING_SUFFIX)
        try:
            shutil.copytree(twin, tmp)
            if run_dir.exists():
                aside = tmp_beside(run_dir, REPLACED_SUFFIX)
                os.replace(run_dir, aside)
                os.replace(tmp, run_dir)
                shutil.rmtree(aside, ignore_errors=True)
            else:
                os.replace(tmp, run_dir)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        log(f"[{name}] {run_dir.relative_to(out)}: the same run as {twin.relative_to(out)}; copied")
        return True
    return False


def _remove_copy_leftovers(run_dir: Path) -> None:
    """The hidden siblings a killed :func:`_copy_twin` of `run_dir` left behind."""
    if not run_dir.parent.is_dir():
        return
    for suffix in (COPYING_SUFFIX, REPLACED_SUFFIX):
        for left in run_dir.parent.glob(f".{run_dir.name}.*{suffix}"):
            shutil.rmtree(left, ignore_errors=True)


def run_experiment(name: str, artifacts: str, *, out: Path = Path("results"), seeds: Sequence[int] = range(5),
                   preset: str = "cpu-small", overrides: Sequence[str] = (), resume: bool = True,
                   rows: Sequence[str] | None = None, jobs: int = 1, eval_seed: int | None = None,
                   reps: int | None = None, figures: bool = True,
                   log: Callable[[str], None] = print) -> Path:
    """Run protocol `name` over `seeds`; returns the path of its table.md.

    Finished runs are reused (`resume`), also from another experiment under `out` when their
    identity matches. Stage-1 priors are trained first, once per distinct `stage1_key`, then every
    stage-2 run + evaluation (seeded by `eval_seed`, default `model.evaluate.EVAL_SEED`); with
    `jobs` > 1 both phases run in parallel processes. Results do not depend on `jobs` (every run
    is seeded on its own). With `jobs` > 1 latency is re-measured at the end in this process, one
    model at a time, so parallel jobs do not distort it. `reps`: bootstrap resamples.
    """
    from model.calibration_breakdown import breakdown_summary
    from model.eval_passes import EVAL_SEED
    from model.evaluate import measure_run_latency
    from model.per_sample import read_per_sample
    from model.stats import REPS
    from model.training.context import open_artifacts
    from model.training.identity import identity_mismatch, run_identity, stage1_identity, stage1_key

    eval_seed = EVAL_SEED if eval_seed is None else eval_seed
    reps = REPS if reps is None else reps
    seeds = list(seeds)
    if name not in PROTOCOLS:
        raise ConfigError(f"unknown experiment {name!r}; choose one of {', '.join(PROTOCOLS)} (or all)")
    if not seeds:
        raise ConfigError("no seeds given; pass --seeds 5 or --seeds 0,1,2")
    protocol = PROTOCOLS[name]
    selected = [r for r in protocol.rows if rows is None or r.slug in rows or r.model in rows
                or r.run_slug in rows]
    if not selected:
        raise ConfigError(f"--rows matches no row of {name}; rows: {', '.join(r.slug for r in protocol.rows)}")
    out = Path(out)
    root, prior_cache = out / name, out / "priors"
    t_start = time.perf_counter()
    by_dir: dict[Path, _Job] = {}
    for row in selected:
        if row.model not in MODELS:
            raise ConfigError(f"protocol {name}: unknown model {row.model}")
        for seed in seeds:
            run_dir = root / "runs" / row.run_slug / f"seed{seed}"
            if run_dir in by_dir:
                by_dir[run_dir] = _Job((*by_dir[run_dir].rows, row), seed, by_dir[run_dir].cfg, run_dir)
                continue
            cfg = load_config(preset, [*overrides, *row.overrides, f"model.name={row.model}",
                                       f"run.seed={seed}", f"data.artifacts={artifacts}"])
            if seed == seeds[0]:
                atomic_write_text(root / "configs" / f"{row.run_slug}.toml", dump_toml(cfg))
            by_dir[run_dir] = _Job((row,), seed, cfg, run_dir)
    todo = list(by_dir.values())
    manifest = open_artifacts(todo[0].cfg)

    def drop_if_stale(run_dir: Path, identity: dict[str, Any], what: str) -> None:
        why = identity_mismatch(run_dir, identity)
        if why:
            log(f"[{name}] {what} in {run_dir} differs ({why}); training it again")
            shutil.rmtree(run_dir)

    if resume:  # a recorded run of another identity (new artifacts, changed preset) is stale
        for j in todo:
            ident = run_identity(j.cfg, manifest)
            drop_if_stale(j.run_dir, ident, f"{j.rows[0].label} seed {j.seed}: the run")
            if _evaluated(j.run_dir, eval_seed) is None:
                _copy_twin(j.run_dir, ident, out, eval_seed, log, name)
    done: dict[Path, dict[str, Any]] = {}  # run dir -> metrics.json of the finished evaluations
    if resume:
        done = {j.run_dir: m for j in todo if (m := _evaluated(j.run_dir, eval_seed)) is not None}
    pending = [j for j in todo if j.run_dir not in done]
    priors: dict[str, Any] = {}
    for j in pending:
        if j.cfg.model.uses_prior:
            priors.setdefault(stage1_key(j.cfg, manifest), j.cfg)
    for key, c in priors.items():  # cached priors are reused even with --fresh: drop stale ones
        drop_if_stale(prior_cache / key, stage1_identity(c, manifest), f"prior {key}")
    if priors:
        log(f"[{name}] stage 1: {len(priors)} distinct prior(s), {jobs} job(s)")
    cpu = {"stage1": 0.0, "stage2": 0.0, "eval": 0.0}
    for key, tm in zip(priors, _map(_stage1_job, [(c, prior_cache / k) for k, c in priors.items()], jobs),
                       strict=True):
        cpu["stage1"] += tm["cpu_s"]
        log(f"[{name}] prior {key} ready ({tm['wall_s']:.1f}s, cpu {tm['cpu_s']:.1f}s)")

    outs = _map(_stage2_job, [(j.cfg, j.run_dir, prior_cache, resume, eval_seed, j.seed == seeds[0])
                              for j in pending], jobs)
    for j, (metrics, tm) in zip(pending, outs, strict=True):
        done[j.run_dir] = metrics
        cpu["stage2"] += tm["cpu_s"] - tm["eval_cpu_s"]
        cpu["eval"] += tm["eval_cpu_s"]
        log(f"[{name}] {j.rows[0].label} {j.rows[0].group} seed {j.seed}: minADE_1={metrics['minADE_1']:.3f} "
            f"NLL={metrics['NLL']:.3f} ECE={metrics['ECE']:.3f} ({tm['wall_s']:.1f}s, cpu {tm['cpu_s']:.1f}s "
            f"of which evaluation {tm['eval_cpu_s']:.1f}s)")
    results: dict[str, list[dict[str, Any]]] = {}
    columns: dict[str, list[dict[str, np.ndarray]]] = {}
    for j in todo:
        metrics = dict(done[j.run_dir])
        metrics["train_city"] = j.cfg.data.train_city
        if jobs > 1:  # measured under parallel load: measure again, alone
            metrics.update(measure_run_latency(j.run_dir))
        cols = read_per_sample(j.run_dir)
        for row in j.rows:
            sub = row_columns(row, cols)
            results.setdefault(row.slug, []).append(row_metrics(row, metrics, cols))
            columns.setdefault(row.slug, []).append(sub)
    stats = paired_stats(protocol, results, columns, reps=reps)
    table = format_table(protocol, results, seeds, stats, reps) + latency_lines(protocol, results)
    figs = write_figures(protocol, root, stats, columns) if figures else []
    if figs:
        table += "\nFigures: " + ", ".join(f"[{f}]({f})" for f in figs) + ".\n"
    elapsed = time.perf_counter() - t_start
    trained = len(pending)
    table += (f"\nPreset `{preset}`, artifacts `{artifacts}` (dataset `{manifest.get('dataset_id')}`), "
              f"evaluation seed {eval_seed}, {jobs} parallel job(s) on {os.cpu_count()} CPU core(s); "
              f"{trained} of {len(todo)} run(s) trained or evaluated in this invocation; wall time {elapsed:.0f} s "
              f"(CPU time of those jobs: stage 1 {cpu['stage1']:.0f} s, stage 2 {cpu['stage2']:.0f} s, "
              f"evaluation {cpu['eval']:.0f} s).\n")
    atomic_write_text(root / "table.md", table)
    atomic_write_json(root / "stats.json", {"protocol": name, "seeds": seeds, "reps": reps,
                                            "reference": protocol.reference, "rows": stats,
                                            "calibration": breakdown_summary(selected, results)})
    atomic_write_json(root / "results.json", {
        "protocol": name, "preset": preset, "seeds": seeds, "artifacts": artifacts,
        "dataset_id": manifest.get("dataset_id"), "eval_seed": eval_seed,
        "overrides": list(overrides), "wall_time_s": elapsed, "jobs": jobs, "trained_or_evaluated": trained,
        "cpu_s": cpu,
        "rows": [{"slug": r.slug, "run": r.run_slug, "group": r.group, "label": r.label, "model": r.model,
                  "test_city": r.test_city, "overrides": list(r.overrides), "per_seed": results.get(r.slug, [])}
                 for r in selected],
    })
    return root / "table.md"


def run_all(artifacts: str, *, out: Path = Path("results"), names: Sequence[str] = EXPERIMENTS,
            log: Callable[[str], None] = print, **kwargs) -> Path:
    """Every protocol of `names` in turn (shared priors, copied twin runs), then
    OUT/index.md (:func:`write_index`). Returns index.md."""
    out = Path(out)
    t0 = time.perf_counter()
    for name in names:
        run_experiment(name, artifacts, out=out, log=log, **kwargs)
    return write_index(out, names, total_wall_s=time.perf_counter() - t0)


def write_index(out: Path, names: Sequence[str] = EXPERIMENTS, *, total_wall_s: float | None = None) -> Path:
    """OUT/index.md: one line per table that OUT holds, read from its own ``results.json`` (seeds,
    preset, wall time and CPU time of the invocation that wrote it), and the totals. Tables run
    by separate invocations (e.g. Table I with more seeds) are described as they were run.
    ``total_wall_s``: the wall time of one invocation that wrote them all (else the sum)."""
    out = Path(out)
    lines, wall, cpu_total, setups = [], 0.0, 0.0, set()
    for name in names:
        path = out / name / "results.json"
        if not path.exists():
            continue
        res = json.loads(path.read_text())
        cpu = sum(res["cpu_s"].values())
        wall += res["wall_time_s"]
        cpu_total += cpu
        setups.add((res["preset"], res["artifacts"], res["jobs"]))
        seeds = res["seeds"]
        lines.append(f"| [{PROTOCOLS[name].title}]({name}/table.md) | {len(seeds)} ({', '.join(map(str, seeds))}) "
                     f"| {res['trained_or_evaluated']} | {res['wall_time_s']:.0f} s | {cpu:.0f} s |")
    total = wall if total_wall_s is None else total_wall_s
    setup = "; ".join(f"preset `{p}`, artifacts `{a}`, {j} parallel job(s)" for p, a, j in sorted(setups))
    text = "\n".join([
        "# Experiment tables", "",
        f"Written by `shift-train experiment` ({setup}; {os.cpu_count()} CPU core(s)). Per table: its seeds, the "
        "runs its invocation trained or evaluated (finished runs are reused, so a re-run is faster), and "
        "that invocation's wall time and the CPU time of its jobs:", "",
        "| table | seeds | runs trained or evaluated | wall time | CPU time of its jobs |", "|---|---|---|---|---|",
        *lines, f"| all | | | {total:.0f} s ({total / 60:.1f} min) | {cpu_total:.0f} s |", ""])
    atomic_write_text(out / "index.md", text)
    return out / "index.md"
