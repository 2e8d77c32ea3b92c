"""What an experiment reports, from its finished runs: the per-seed metrics of a row
(:func:`row_metrics`), the paired differences of every row against its group's reference with
95 % intervals over seeds and over test scenes (:func:`paired_stats`, ``model.stats``), the
Markdown tables of ``table.md`` (:func:`format_table`) and the figures (:func:`write_figures`:
paired_differences.png, reliability.png). ``model.experiments`` defines the protocols and runs
them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from model.experiments import Protocol, Row

__all__ = ["DIFF_METRICS", "SIZING_METRIC", "format_table", "latency_lines", "paired_stats", "row_columns",
           "row_metrics", "write_figures"]

#: Paired differences vs the reference: (metric, column name, statistic of model.stats: "mean" of
#: the metric's per-sample column, or "ece:<confidence column>").
DIFF_METRICS = (("minADE_1", "minADE₁", "mean"), ("minADE_5", "minADE₅", "mean"), ("minFDE_1", "minFDE₁", "mean"),
                ("NLL", "NLL (T)", "mean"), ("ECE", "ECE (T)", "ece:conf"),
                ("ECE_motionT", "ECE (T/motion)", "ece:conf_motionT"), ("RNK", "RNK", "mean"),
                ("viol_top1/all", "RuleViol₁", "mean"))
#: The metric whose detectable difference the protocol is sized for.
SIZING_METRIC = "minADE_1"


# ----------------------------------------------------------------------------- per-seed metrics

def row_columns(row: Row, cols: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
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
    return _row_metrics(row, metrics, row_columns(row, cols))


def _row_metrics(row: Row, metrics: dict[str, Any], sub: dict[str, np.ndarray]) -> dict[str, Any]:
    """:func:`row_metrics` on the row's columns ``sub`` (:func:`row_columns`); ``calibration``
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


def latency_lines(protocol: Protocol, results: dict[str, list[dict[str, Any]]]) -> str:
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

def write_figures(protocol: Protocol, root: Path, stats: dict[str, dict[str, Any]],
             columns: dict[str, list[dict[str, np.ndarray]]]) -> list[str]:
    """paired_differences.png (intervals of the main differences) and reliability.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from model.metrics import ECE
    from model.plots import save_figure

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
        written.append(save_figure(fig, root / "paired_differences.png").name)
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
        written.append(save_figure(fig, root / "reliability.png").name)
    return written
