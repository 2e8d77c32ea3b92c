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
settings are identical (cache key `model.train.stage1_key`: dataset id, seed, train city,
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
"""

from __future__ import annotations

import json
import math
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
from model.runtime import atomic_write_json, atomic_write_text

__all__ = ["EXPERIMENTS", "PROTOCOLS", "Row", "Protocol", "format_table", "paired_stats", "row_metrics",
           "run_all", "run_experiment", "write_index"]

TABLE_METRICS = (("minADE_1", "minADE₁"), ("minADE_5", "minADE₅"), ("minFDE_1", "minFDE₁"),
                 ("NLL_raw", "NLL raw"), ("NLL", "NLL (T)"), ("ECE_raw", "ECE raw"), ("ECE", "ECE (T)"),
                 ("ECE_motionT", "ECE (T/motion)"), ("RNK", "RNK"), ("viol_top1/all", "RuleViol₁"))
#: Paired differences vs the reference: (metric, column name, statistic of model.stats: "mean" of
#: the metric's per-sample column, or "ece:<confidence column>").
DIFF_METRICS = (("minADE_1", "minADE₁", "mean"), ("minADE_5", "minADE₅", "mean"), ("minFDE_1", "minFDE₁", "mean"),
                ("NLL", "NLL (T)", "mean"), ("ECE", "ECE (T)", "ece:conf"),
                ("ECE_motionT", "ECE (T/motion)", "ece:conf_motionT"), ("RNK", "RNK", "mean"),
                ("viol_top1/all", "RuleViol₁", "mean"))
#: The metric whose detectable difference the protocol is sized for.
SIZING_METRIC = "minADE_1"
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


# ----------------------------------------------------------------------------- per-seed metrics

def _row_columns(row: Row, cols: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The per-sample columns of the row's test samples (its `test_city`, else all)."""
    if not row.test_city:
        return cols
    keep = cols["city"] == row.test_city
    return {k: v[keep] for k, v in cols.items()}


def row_metrics(row: Row, metrics: dict[str, Any], cols: dict[str, np.ndarray]) -> dict[str, Any]:
    """One seed's table metrics of `row`: the run's metrics.json (latency, temperature, AUROC,
    prior quality) with every per-sample metric recomputed on the row's test samples (its
    `test_city`, else all), plus the rule-violation rates restricted to the samples where each
    rule is active (``active_viol_top1/<rule>``...)."""
    return _row_metrics(row, metrics, _row_columns(row, cols))


def _row_metrics(row: Row, metrics: dict[str, Any], sub: dict[str, np.ndarray]) -> dict[str, Any]:
    """:func:`row_metrics` on the row's columns ``sub`` (:func:`_row_columns`); ``calibration``
    (:func:`model.calibration_breakdown.calibration_breakdown`) is recomputed on them too."""
    from model.calibration_breakdown import calibration_breakdown
    from model.stats import ece

    out = {k: v for k, v in metrics.items() if k not in ("by_city", "calibration")}
    n = len(sub["city"])
    out["n_samples"] = n
    for key, v in sub.items():
        if v.dtype.kind in "fiub" and key not in ("sample_idx", "gt_class", "top1", "ood", "velocity"):
            out[key] = float(np.mean(v)) if n else math.nan
    out["ECE"], out["ECE_raw"] = ece(sub, "conf"), ece(sub, "conf_raw")
    if "conf_motionT" in sub:
        out["ECE_motionT"] = ece(sub, "conf_motionT")
    if "velocity" in sub:  # the breakdown of the row's samples (runs evaluated before it have none)
        out["calibration"] = calibration_breakdown(sub, temperature=metrics.get("posthoc_temperature"))
    for key in [k for k in sub if k.startswith("active/")]:
        rule = key.split("/", 1)[1]
        act = sub[key] > 0
        for kind in ("viol_top1", "viol_top5", "viol_mass"):
            col = sub.get(f"{kind}/{rule}")
            if col is not None:
                out[f"active_{kind}/{rule}"] = float(col[act].mean()) if act.any() else math.nan
    train_city = metrics.get("train_city", "")
    if row.test_city and train_city == row.test_city:  # AUROC is the model's, shown on its OoD row
        out.pop("auroc_epistemic", None)
        out.pop("auroc_aleatoric", None)
    return out


# ----------------------------------------------------------------------------- paired statistics

def paired_stats(protocol: Protocol, results: dict[str, list[dict[str, Any]]],
                 columns: dict[str, list[dict[str, np.ndarray]]], *, reps: int | None = None,
                 seed: int | None = None) -> dict[str, dict[str, Any]]:
    """Per non-reference row and metric of `DIFF_METRICS`: the paired difference to the group's
    reference row (``protocol.reference``, SNGP_U) over seeds (t) and over test scenes (paired
    bootstrap, also over single samples for comparison), whether both intervals resolve it, and
    the detectable difference (the larger half-width relative to the reference mean).

    ``results[slug]``: per-seed metric dicts; ``columns[slug]``: per-seed per-sample columns
    (the row's test samples, same order for every row of a group)."""
    from model import stats as st

    reps = st.REPS if reps is None else reps
    seed = st.BOOT_SEED if seed is None else seed
    out: dict[str, dict[str, Any]] = {}
    for group in dict.fromkeys(r.group for r in protocol.rows):
        rows = [r for r in protocol.rows if r.group == group]
        ref = next((r for r in rows if r.model == protocol.reference), None)
        if ref is None or not columns.get(ref.slug):
            continue
        ref_cols = columns[ref.slug]
        n = len(ref_cols[0]["sample_idx"])
        scenes = ref_cols[0]["scene"]
        counts = {"scenes": st.bootstrap_counts(n, reps, seed, clusters=scenes),
                  "samples": st.bootstrap_counts(n, reps, seed)}
        for r in rows:
            if r is ref or not columns.get(r.slug):
                continue
            cols = columns[r.slug]
            if len(cols) != len(ref_cols):
                raise ValueError(f"{r.label}: {len(cols)} seeds vs {len(ref_cols)} for {ref.label}")
            for a, b in zip(cols, ref_cols, strict=True):
                if not np.array_equal(a["sample_idx"], b["sample_idx"]):
                    raise ValueError(f"{r.label} and {ref.label} were evaluated on different test samples")
            entry: dict[str, Any] = {"reference": ref.slug}
            for key, _, kind in DIFF_METRICS:
                conf_col = kind.split(":", 1)[1] if kind.startswith("ece:") else None
                if (cols[0].get(conf_col or key) is None or ref_cols[0].get(conf_col or key) is None):
                    continue  # runs evaluated before the column existed
                stat = st.ece_statistic(conf_col) if conf_col else st.mean_statistic(key)
                model_vals = [m.get(key, math.nan) for m in results[r.slug]]
                ref_vals = [m.get(key, math.nan) for m in results[ref.slug]]
                by_seed = st.paired_seed_interval(model_vals, ref_vals)
                boot = {unit: st.paired_bootstrap(cols, ref_cols, stat, counts=c, clusters=scenes if unit == "scenes" else None)
                        for unit, c in counts.items()}
                ref_mean = float(np.nanmean(ref_vals))
                both = [by_seed, boot["scenes"]]
                entry[key] = {
                    "reference_mean": ref_mean,
                    "seeds": by_seed.to_dict(), "bootstrap_scenes": boot["scenes"].to_dict(),
                    "bootstrap_samples": boot["samples"].to_dict(),
                    "resolved": all(i.resolved for i in both),
                    "detectable_relative": st.detectable_difference(both, ref_mean),
                }
            out[r.slug] = entry
    return out


# ----------------------------------------------------------------------------- tables

def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    v = np.asarray([x for x in values if x is not None and not math.isnan(x)], dtype=np.float64)
    if v.size == 0:
        return math.nan, math.nan
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else 0.0


def _digits(m: float) -> int:
    return 3 if abs(m) < 1 else 2


def _cell(values: Sequence[float]) -> str:
    m, s = _mean_std(values)
    if math.isnan(m):
        return "–"
    d = _digits(m)
    return f"{m:.{d}f} ± {s:.{d}f}"


def _num(x: float, d: int) -> str:
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{d}f}".replace("-", "−")


def _mean(values: Sequence[float]) -> float:
    return _mean_std(values)[0]


def _calibration_note(results: dict[str, list[dict[str, Any]]]) -> str:
    """Say how NLL/ECE (T) relate to the raw columns."""
    temps = [m["posthoc_temperature"] for runs in results.values() for m in runs if "posthoc_temperature" in m]
    if not temps or all(t == 1.0 for t in temps):
        return " NLL (T) / ECE (T) equal the raw values (no post-hoc calibration)."
    return (f" (T): after a post-hoc temperature fitted on the validation NLL of every model alike "
            f"(T in [{min(temps):.2f}, {max(temps):.2f}]); raw: before it. Rankings, hence "
            "minADE/minFDE/RNK/RuleViol, are unaffected.")


def _main_table(protocol: Protocol, results: dict[str, list[dict[str, Any]]], seeds: Sequence[int]) -> list[str]:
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
    if any(k.startswith("auroc") for k, _ in cols):
        lines += ["", "AUROC: how well the epistemic (aleatoric) uncertainty separates the other city's test "
                  "samples (OoD) from the training city's, over the whole test role; one value per trained "
                  "model, shown on its OoD row."]
    return lines


def _interval_text(iv: dict[str, Any], d: int) -> str:
    if iv is None or math.isnan(iv.get("low", math.nan)):
        return "–"
    return f"[{_num(iv['low'], d)}, {_num(iv['high'], d)}]"


def _diff_table(protocol: Protocol, stats: dict[str, dict[str, Any]], n_seeds: int, reps: int) -> list[str]:
    ref_label = next((r.label for r in protocol.rows if r.model == protocol.reference), protocol.reference)
    grouped = any(r.group for r in protocol.rows)
    lines = ["", f"**Paired difference vs {ref_label}** (model − reference, same seeds and test samples; "
             f"first interval: 95 % t interval over the {n_seeds} paired seeds; second: 95 % paired bootstrap "
             f"over test scenes, {reps} resamples, the same for both models, averaged over seeds). "
             "✓ both intervals exclude 0 (resolved), s only the seed interval, b only the bootstrap; "
             f"MDD: the difference in {SIZING_METRIC.replace('_', '')} these intervals can resolve (larger "
             "half-width, relative to the reference mean).", ""]
    head = (["Group"] if grouped else []) + ["Model"] + [f"Δ {name}" for _, name, _ in DIFF_METRICS] + \
        [f"MDD {SIZING_METRIC.replace('_', '')}"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    last = None
    for r in protocol.rows:
        entry = stats.get(r.slug)
        if entry is None:
            continue
        cells = []
        for key, _, _ in DIFF_METRICS:
            e = entry.get(key)
            if e is None:
                cells.append("–")
                continue
            d = _digits(e["reference_mean"])
            s_ok, b_ok = e["seeds"]["resolved"], e["bootstrap_scenes"]["resolved"]
            mark = "✓" if s_ok and b_ok else "s" if s_ok else "b" if b_ok else ""
            cells.append(f"{_num(e['seeds']['estimate'], d)} {_interval_text(e['seeds'], d)} "
                         f"{_interval_text(e['bootstrap_scenes'], d)} {mark}".rstrip())
        mdd = entry.get(SIZING_METRIC, {}).get("detectable_relative", math.nan)
        cells.append("–" if math.isnan(mdd) else f"{100 * mdd:.1f} %")
        prefix = ([r.group if r.group != last else ""] if grouped else [])
        last = r.group
        lines.append("| " + " | ".join([*prefix, r.label, *cells]) + " |")
    return lines


def _rule_names(results: dict[str, list[dict[str, Any]]]) -> list[str]:
    names: list[str] = []
    for runs in results.values():
        for m in runs:
            names += [k.split("/", 1)[1] for k in m if k.startswith("viol_mass/") and k.split("/", 1)[1] not in names]
    return sorted(n for n in names if n != "all") + (["all"] if "all" in names else [])


def _rule_tables(protocol: Protocol, results: dict[str, list[dict[str, Any]]]) -> list[str]:
    rules = _rule_names(results)
    if not rules:
        return []
    grouped = any(r.group for r in protocol.rows)
    lines: list[str] = []
    groups = list(dict.fromkeys(r.group for r in protocol.rows))
    share = {g: {rule: _mean([m.get(f"active/{rule}", math.nan) for r in protocol.rows if r.group == g
                              for m in results.get(r.slug, [])]) for rule in rules} for g in groups}
    uniform = all(np.allclose(list(share[g].values()), list(share[groups[0]].values()), equal_nan=True)
                  for g in groups)
    for prefix, what in (("", "all test samples"), ("active_", "the test samples where the rule is active "
                                                   "(some anchor violates it)")):
        lines += ["", f"**Rule violations of the predictions, {what}**: top-1 violation rate / share of the "
                  "top-5 anchors that violate / probability mass on violating anchors (mean over seeds; "
                  "`all` = any rule).", ""]
        if prefix and not uniform:
            lines[-1:-1] = ["", "Share of the test samples where each rule is active: " + "; ".join(
                f"{g or 'all'}: " + ", ".join(f"{rule} {100 * share[g][rule]:.0f} %" for rule in rules)
                for g in groups) + "."]
        head = (["Group"] if grouped else []) + ["Model"] + \
            [f"{rule}" + (f" (active {100 * share[groups[0]][rule]:.0f} %)" if prefix and uniform else "")
             for rule in rules]
        lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        last = None
        for r in protocol.rows:
            runs = results.get(r.slug, [])
            cells = [" / ".join(_num(_mean([m.get(f"{prefix}{kind}/{rule}", math.nan) for m in runs]), 3)
                                for kind in ("viol_top1", "viol_top5", "viol_mass")) for rule in rules]
            pre = ([r.group if r.group != last else ""] if grouped else [])
            last = r.group
            lines.append("| " + " | ".join([*pre, r.label, *cells]) + " |")
    return lines


def _prior_table(protocol: Protocol, results: dict[str, list[dict[str, Any]]]) -> list[str]:
    rows = [r for r in protocol.rows if any("prior_quality" in m for m in results.get(r.slug, []))]
    if not rows:
        return []
    first = next(m["prior_quality"] for m in results[rows[0].slug] if "prior_quality" in m)
    rules = sorted(k.split("/", 1)[1] for k in first if k.startswith("brier/") and k != "brier/all")
    rules += ["all"] if "brier/all" in first else []
    grouped = any(r.group for r in protocol.rows)
    lines = ["", "**Stage-1 prior on the validation rule labels** (its compliance probabilities; mean over seeds): "
             "AUROC pooled over the anchors of the samples where the rule is active / mean per-sample AUROC "
             "there / Brier score over every anchor. The prior is trained on the AND of its rule sets "
             "(`all`); per rule it is scored against that rule alone.", ""]
    head = (["Group"] if grouped else []) + ["Prior of"] + rules
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    seen: set[tuple] = set()
    last = None
    for r in rows:
        key = (r.run_slug, r.group.split(" → ")[0])
        if key in seen:  # geo: one prior per trained model, listed once
            continue
        seen.add(key)
        q = [m["prior_quality"] for m in results[r.slug] if "prior_quality" in m]
        cells = [" / ".join(_num(_mean([x.get(f"{k}/{rule}", math.nan) for x in q]), 3 if k == "brier" else 2)
                            for k in ("auroc", "auroc_within", "brier")) for rule in rules]
        pre = ([r.group if r.group != last else ""] if grouped else [])
        last = r.group
        lines.append("| " + " | ".join([*pre, r.label, *cells]) + " |")
    return lines


def _latency_lines(protocol: Protocol, results: dict[str, list[dict[str, Any]]]) -> str:
    """Per-sample latency per model (SHIFT vs CoverNet first), beside the table."""
    by_model: dict[str, list[float]] = {}
    seen: set[str] = set()
    for r in protocol.rows:
        if r.run_slug in seen:  # rows sharing a trained model (geo ID/OoD) count it once
            continue
        seen.add(r.run_slug)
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


def format_table(protocol: Protocol, results: dict[str, list[dict[str, Any]]], seeds: Sequence[int],
                 stats: dict[str, dict[str, Any]] | None = None, reps: int | None = None) -> str:
    """Markdown: the paper-shaped table (mean ± std over seeds); with ``stats``
    (:func:`paired_stats`) the paired differences vs SNGP_U, the rule-violation tables and the
    prior-quality table and the calibration breakdown
    (:func:`model.calibration_breakdown.breakdown_lines`) follow."""
    from model.calibration_breakdown import breakdown_lines
    from model.stats import REPS

    lines = _main_table(protocol, results, seeds)
    if stats:
        lines += _diff_table(protocol, stats, len(seeds), REPS if reps is None else reps)
    lines += _rule_tables(protocol, results) if stats is not None else []
    lines += _prior_table(protocol, results) if stats is not None else []
    lines += breakdown_lines(protocol.rows, results) if stats is not None else []
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- figures

def _figures(protocol: Protocol, root: Path, stats: dict[str, dict[str, Any]],
             columns: dict[str, list[dict[str, np.ndarray]]]) -> list[str]:
    """paired_differences.png (intervals of the main differences) and reliability.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from model.metrics import ECE
    from model.plots import _save

    written = []
    rows = [r for r in protocol.rows if r.slug in stats]
    if rows:
        keys = [("minADE_1", "Δ minADE₁ (m)"), ("NLL", "Δ NLL (T)"), ("viol_top1/all", "Δ RuleViol₁")]
        fig, axes = plt.subplots(1, len(keys), figsize=(3.6 * len(keys), 0.45 * len(rows) + 1.4), sharey=True)
        ys = np.arange(len(rows))[::-1]
        for ax, (key, title) in zip(np.atleast_1d(axes), keys, strict=True):
            for y, r in zip(ys, rows, strict=True):
                e = stats[r.slug].get(key)
                if e is None:
                    continue
                s, b = e["seeds"], e["bootstrap_scenes"]
                ax.plot([b["low"], b["high"]], [y - 0.12] * 2, color="#dd8452", lw=2.5,
                        label="bootstrap over scenes" if y == ys[0] else None)
                ax.plot([s["low"], s["high"]], [y + 0.12] * 2, color="#4c72b0", lw=2.5,
                        label="t over seeds" if y == ys[0] else None)
                ax.plot([s["estimate"]], [y], "ko", ms=4)
            ax.axvline(0, color="k", lw=0.8, ls="--")
            ax.set_title(title, fontsize=9)
        ax0 = np.atleast_1d(axes)[0]
        ax0.set_yticks(ys)
        ax0.set_yticklabels([f"{r.group} · {r.label}" if r.group else r.label for r in rows], fontsize=7)
        ax0.legend(fontsize=7, loc="best")
        fig.suptitle(f"{protocol.title}: paired difference vs SNGP_U (95 %)", fontsize=9)
        written.append(_save(fig, root / "paired_differences.png").name)
    shown = [r for r in protocol.rows if columns.get(r.slug)]
    if shown:
        ncol = min(4, len(shown))
        nrow = math.ceil(len(shown) / ncol)
        fig, axes = plt.subplots(nrow, ncol, figsize=(2.6 * ncol, 2.6 * nrow), squeeze=False)
        for ax, r in zip(axes.ravel(), shown, strict=False):
            conf = {k: np.concatenate([c[k] for c in columns[r.slug]]) for k in ("conf", "conf_raw", "correct")}
            for key, color, name in (("conf_raw", "#999999", "raw"), ("conf", "#4c72b0", "after T")):
                ece = ECE(15)
                ece.update_top1(torch.from_numpy(np.ascontiguousarray(conf[key])), torch.from_numpy(conf["correct"]))
                rel = ece.reliability()
                ok = rel["count"] > 0
                ax.plot(rel["confidence"][ok], rel["accuracy"][ok], "o-", ms=3, color=color, label=name)
            ax.plot([0, 1], [0, 1], "k--", lw=0.8)
            ax.set_xlim(0, 1)
            ax.set_ylim(0, 1)
            ax.set_title((f"{r.group}\n" if r.group else "") + r.label, fontsize=7)
            ax.tick_params(labelsize=6)
        for ax in axes.ravel()[len(shown):]:
            ax.axis("off")
        axes[0, 0].legend(fontsize=6)
        fig.suptitle("accuracy vs confidence of the top-1 anchor (15 bins, pooled over seeds)", fontsize=8)
        written.append(_save(fig, root / "reliability.png").name)
    return written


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
    from model.train import run_stage1

    t0, c0 = time.perf_counter(), time.process_time()
    run_stage1(cfg, prior_dir, resume=True)
    return _timed(prior_dir, t0, c0)


def _stage2_job(cfg, run_dir: Path, prior_cache: Path, resume: bool, eval_seed: int,
                figures: bool) -> tuple[dict[str, Any], dict]:
    """Train and evaluate one run; ``figures``: its BEV figures too (the first seed of a row only:
    the others would repeat them, and choosing them costs a pass of the prior over the test role)."""
    from model.evaluate import evaluate_run
    from model.train import run_full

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


def _copy_twin(run_dir: Path, identity: dict[str, Any], out: Path, eval_seed: int, log, name: str) -> bool:
    """Copy a finished run of the same identity from another experiment under `out`."""
    for meta in sorted(out.glob(f"*/runs/*/{run_dir.name}/run.json")):
        twin = meta.parent
        if twin == run_dir or _evaluated(twin, eval_seed) is None:
            continue
        try:
            if json.loads(meta.read_text()).get("identity") != identity:
                continue
        except json.JSONDecodeError:
            continue
        if run_dir.exists():
            shutil.rmtree(run_dir)
        shutil.copytree(twin, run_dir)
        log(f"[{name}] {run_dir.relative_to(out)}: the same run as {twin.relative_to(out)}; copied")
        return True
    return False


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
    from model.evaluate import EVAL_SEED, measure_run_latency, read_per_sample
    from model.stats import REPS
    from model.train import (
        identity_mismatch,
        open_artifacts,
        run_identity,
        stage1_identity,
        stage1_key,
    )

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
            sub = _row_columns(row, cols)
            results.setdefault(row.slug, []).append(_row_metrics(row, metrics, sub))
            columns.setdefault(row.slug, []).append(sub)
    stats = paired_stats(protocol, results, columns, reps=reps)
    table = format_table(protocol, results, seeds, stats, reps) + _latency_lines(protocol, results)
    figs = _figures(protocol, root, stats, columns) if figures else []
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
