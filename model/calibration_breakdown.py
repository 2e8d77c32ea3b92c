"""Where the top-1 ECE comes from: per stratum (standstill / moving / unknown speed, per city) and
per confidence bin, before and after the post-hoc temperature.

Convention: the main ECE's, unchanged (:class:`model.metrics.ECE`: Guo et al. 2017, "On
calibration of modern neural networks", Sec. 2, i.e. the equal-width binned ECE of Naeini et al.
2015, with M = 15 right-closed bins ``(m/M, (m+1)/M]``, a confidence on an edge in the lower bin,
``p = 1.0`` in the last). Every number here is computed from the running sums of one
:class:`~model.metrics.ECE` per stratum (``ECE.update_top1``), so the binning is not re-implemented.

Shapes: N samples (the columns of ``eval/per_sample.parquet``: ``conf`` / ``conf_raw`` [N] float32
top-1 probability after / before the temperature, ``correct`` [N] 0/1 top-1 correctness, ``city``
[N] str, ``velocity`` [N] float m/s with NaN where unknown); B = M bins.

Strata (two partitions of the N samples):

- motion: ``standstill`` iff ``|velocity| < 0.5 m/s``, ``moving`` iff ``|velocity| >= 0.5``,
  ``unknown`` iff the velocity is NaN (samples.parquet's ``state_nan_mask`` bit 0: the first
  annotation of a track has no backward difference; the table stores 0.0 there, which is *not*
  standstill). 0.5 m/s is the project's stopped-agent threshold (``STATIONARY_SPEED`` of
  ``pipeline.rulekit.api``, copied because ``model`` never imports ``pipeline``); ``velocity`` is
  the devkit's backward-difference speed over the previous 0.5 s, the same quantity;
- city: one stratum per city present.

Per stratum s (samples S, n_s = |S|), for the raw and the calibrated probabilities:

- ``ECE``: the ECE of S alone, ``Σ_b |Σ_{i∈S∩b} (acc_i − conf_i)| / n_s``;
- ``confidence``, ``accuracy``: mean top-1 confidence and accuracy of S; ``gap`` =
  ``confidence − accuracy`` (signed: > 0 over-confident, < 0 under-confident; ECE hides the sign);
- ``weighted_ece`` = ``(n_s / N) · ECE_s`` = ``Σ_b |Σ_{i∈S∩b} (acc_i − conf_i)| / N``: the
  count-weighted contribution restricted to S. Over a partition these sum to *at least* the overall
  ECE (triangle inequality per bin), with equality iff in every bin the strata's gaps have the same
  sign; the excess is error that cancels between strata within a bin;
- ``ece_attribution`` = ``Σ_b sign(G_b) · Σ_{i∈S∩b} (acc_i − conf_i) / N`` with
  ``G_b = Σ_{i∈b} (acc_i − conf_i)`` over *all* N samples (accuracy minus confidence: the opposite
  sign of ``gap``): an exact additive split, ``Σ_s ece_attribution_s = ECE`` over
  each partition (a stratum whose error cancels the bin's majority gets a negative share).

``bins`` (all samples): per bin its range ``(lo, hi]``, count, mean confidence and accuracy (NaN
where empty), as in the reliability diagram.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from model.metrics import ECE

__all__ = ["MOTION_STRATA", "STANDSTILL_SPEED", "breakdown_lines", "breakdown_summary", "calibration_breakdown",
           "motion_state", "velocities"]

#: Speed below which a sample counts as standstill (m/s): pipeline.rulekit.api.STATIONARY_SPEED.
STANDSTILL_SPEED = 0.5
MOTION_STRATA = ("standstill", "moving", "unknown")
N_BINS = 15
#: Bit 0 of samples.parquet's ``state_nan_mask``: the velocity was NaN (replaced by 0.0).
NAN_VELOCITY_BIT = 1


def velocities(root: Path, sample_idx: np.ndarray) -> np.ndarray:
    """``velocity`` [N] float32 (m/s) of the samples ``sample_idx`` from ``root/samples.parquet``,
    NaN where it is unknown (NaN in the table, or ``state_nan_mask`` bit 0 set)."""
    from model.data.dataset import sample_columns

    cols = sample_columns(root, sample_idx, ("velocity", "state_nan_mask"))
    v = cols["velocity"].astype(np.float32)
    if "state_nan_mask" in cols:
        v = np.where(cols["state_nan_mask"].astype(np.int64) & NAN_VELOCITY_BIT, np.nan, v).astype(np.float32)
    return v


def motion_state(velocity: np.ndarray) -> np.ndarray:
    """[N] str: ``standstill`` / ``moving`` / ``unknown`` of each speed (the strata above)."""
    out = np.full(np.shape(velocity), "unknown", dtype=object)
    for name, rows in _motion(velocity).items():
        out[rows] = name
    return out.astype(str)


def _motion(velocity: np.ndarray) -> dict[str, np.ndarray]:
    v = np.abs(np.asarray(velocity, dtype=np.float64))
    known = ~np.isnan(v)
    with np.errstate(invalid="ignore"):
        return {"standstill": known & (v < STANDSTILL_SPEED), "moving": known & (v >= STANDSTILL_SPEED),
                "unknown": ~known}


def _ece_of(conf: np.ndarray, correct: np.ndarray, n_bins: int) -> ECE:
    """An :class:`ECE` fed with ``conf [n]`` (binned in its own dtype) and ``correct [n]``."""
    e = ECE(n_bins)
    c = conf if conf.dtype in (np.float32, np.float64) else conf.astype(np.float64)
    if c.size:  # torch needs writable arrays (parquet columns are read-only views)
        e.update_top1(torch.from_numpy(np.require(c, requirements=["C", "W"])),
                      torch.from_numpy(np.require(correct, dtype=np.float64, requirements=["C", "W"])))
    return e


def _f(x: float) -> float:
    return float(x) if np.isfinite(x) else math.nan


def _stratum(e: ECE, sign: np.ndarray, n_total: int) -> dict[str, float]:
    n = int(e.count.sum())
    gap_b = e.acc_sum - e.conf_sum  # [B] Σ (acc − conf) per bin
    ece = e.compute()["ECE"]
    conf = e.conf_sum.sum() / n if n else math.nan
    acc = e.acc_sum.sum() / n if n else math.nan
    return {"n": n, "ECE": _f(ece), "confidence": _f(conf), "accuracy": _f(acc), "gap": _f(conf - acc),
            "weighted_ece": _f(np.abs(gap_b).sum() / n_total) if n_total else math.nan,
            "ece_attribution": _f((sign * gap_b).sum() / n_total) if n_total else math.nan}


def _bins(e: ECE) -> list[dict[str, float]]:
    edges = ECE.bin_edges(e.n_bins).numpy()
    rel = e.reliability()
    return [{"lo": float(edges[b]), "hi": float(edges[b + 1]), "count": int(rel["count"][b]),
             "confidence": _f(rel["confidence"][b]), "accuracy": _f(rel["accuracy"][b])}
            for b in range(e.n_bins)]


def calibration_breakdown(cols: dict[str, np.ndarray], n_bins: int = N_BINS,
                          temperature: float | None = None) -> dict[str, Any]:
    """The breakdown (module docstring) of per-sample columns ``cols`` (``conf``, ``conf_raw``,
    ``correct``, ``city``, ``velocity``, all [N]) over all N rows. Returns
    ``{"raw": P, "calibrated": P, "partitions": {...}, ...}`` with ``P = {"strata": {name: {n, ECE,
    confidence, accuracy, gap, weighted_ece, ece_attribution}}, "bins": [...]}``; ``calibrated``
    uses ``conf`` (after the temperature; equal to ``raw`` without one); ``motion_calibrated``
    (when ``cols`` has ``conf_motionT``) the per-motion-state temperatures'."""
    cities = np.asarray(cols["city"]).astype(str)
    masks = {"all": np.ones(len(cities), dtype=bool), **_motion(cols["velocity"])}
    city_names = sorted(set(cities.tolist()))
    masks.update({c: cities == c for c in city_names})
    correct = np.asarray(cols["correct"], dtype=np.float64)
    out: dict[str, Any] = {
        "convention": f"top-1 ECE, {n_bins} equal-width right-closed bins (m/M, (m+1)/M] "
                      "(Guo et al. 2017; model.metrics.ECE)",
        "n_bins": n_bins, "standstill_speed": STANDSTILL_SPEED,
        "partitions": {"motion": list(MOTION_STRATA), "city": city_names},
    }
    if temperature is not None:
        out["posthoc_temperature"] = float(temperature)
    views = [("raw", "conf_raw"), ("calibrated", "conf")]
    if "conf_motionT" in cols:  # one temperature per motion state (model.calibration)
        views.append(("motion_calibrated", "conf_motionT"))
    for name, key in views:
        conf = np.asarray(cols[key])
        eces = {s: _ece_of(conf[m], correct[m], n_bins) for s, m in masks.items()}
        sign = np.sign(eces["all"].acc_sum - eces["all"].conf_sum)
        n_total = int(masks["all"].sum())
        out[name] = {"strata": {s: _stratum(e, sign, n_total) for s, e in eces.items()},
                     "bins": _bins(eces["all"])}
    return out


# ----------------------------------------------------------------------------- experiment table

def _mean(values: Sequence[float]) -> float:
    v = np.asarray([x for x in values if x is not None and not math.isnan(x)], dtype=np.float64)
    return float(v.mean()) if v.size else math.nan


def _signed(x: float) -> str:
    return "–" if math.isnan(x) else f"{x:+.3f}".replace("-", "−")


def _plain(x: float) -> str:
    return "–" if math.isnan(x) else f"{x:.3f}"


def _summary(runs: list[dict[str, Any]], stratum: str) -> dict[str, float] | None:
    """Means over the seeds' breakdowns ``runs`` of one stratum's n, ECE, gap and attribution,
    raw and after T (``_T``); None when no seed has samples in it."""
    views = ["raw", "calibrated"] + (["motion_calibrated"] if all("motion_calibrated" in r for r in runs) else [])
    got = [tuple(r[v]["strata"].get(stratum) for v in views) for r in runs]
    got = [g for g in got if all(x is not None for x in g) and g[0]["n"] > 0]
    if not got:
        return None
    out = {"n": _mean([g[0]["n"] for g in got]), "seeds": len(got)}
    for i, suffix in enumerate(("_raw", "_T", "_Tm")[:len(views)]):
        for key in ("ECE", "gap", "ece_attribution"):
            out[key + suffix] = _mean([p[i][key] for p in got])
    return out


def _cell(s: dict[str, float] | None) -> str:
    """``ECE raw / ECE (T) (gap raw / gap (T)), n`` of one stratum's :func:`_summary`."""
    if s is None:
        return "–"
    n = f"{s['n']:.0f}" if float(s["n"]).is_integer() else f"{s['n']:.1f}"
    keys = ["_raw", "_T"] + (["_Tm"] if "ECE_Tm" in s else [])
    return (" / ".join(_plain(s["ECE" + k]) for k in keys) + " ("
            + " / ".join(_signed(s["gap" + k]) for k in keys) + f"), n={n}")


def _strata(runs_all: list[dict[str, Any]]) -> list[str]:
    strata = ["all", "standstill", "moving"]
    if any(c["raw"]["strata"].get("unknown", {}).get("n", 0) for c in runs_all):
        strata.append("unknown")
    return strata + sorted({city for c in runs_all for city in c["partitions"]["city"]})


def breakdown_summary(rows: Sequence[Any], results: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """``{slug: {stratum: summary}}`` (means over seeds, :func:`_summary`) of every row whose runs
    have a breakdown (``results[slug][s]["calibration"]``); for stats.json."""
    out: dict[str, Any] = {}
    for r in rows:
        runs = [m["calibration"] for m in results.get(r.slug, []) if "calibration" in m]
        if runs:
            out[r.slug] = {s: v for s in _strata(runs) if (v := _summary(runs, s)) is not None}
    return out


def breakdown_lines(rows: Sequence[Any], results: dict[str, list[dict[str, Any]]]) -> list[str]:
    """Markdown lines of the "Calibration breakdown" table: one line per row (``rows``: objects
    with ``slug``, ``label``, ``group``), one column per stratum (all, standstill, moving, unknown
    when any sample has no velocity, each city present), each cell the means over the seeds of
    the row's ``results[slug][s]["calibration"]`` (:func:`calibration_breakdown` of its test
    samples). Rows whose runs have no breakdown (evaluated before it existed) show "–"; with none
    at all, a one-line note replaces the table."""
    have = {r.slug: [m["calibration"] for m in results.get(r.slug, []) if "calibration" in m] for r in rows}
    if not any(have.values()):
        return ["", "**Calibration breakdown**: not available (the runs' evaluations predate it; "
                "re-evaluate them to add it)."]
    runs_all = [c for v in have.values() for c in v]
    motion = all("motion_calibrated" in c for c in runs_all)
    strata = _strata(runs_all)
    bins = runs_all[0]["n_bins"]
    speed = runs_all[0]["standstill_speed"]
    grouped = any(r.group for r in rows)
    lines = ["", f"**Calibration breakdown** (top-1 ECE, {bins} equal-width bins (m/M, (m+1)/M] as in Guo et al. "
             "2017, on each stratum's test samples alone; mean over seeds): ECE raw / ECE (T)"
             + (" / ECE (T per motion state)" if motion else "") + " (mean confidence − accuracy, raw / (T)"
             + (" / (T per motion state)" if motion else "") + ": > 0 over-confident), n samples. "
             f"Standstill: |velocity| < {speed:g} m/s (the rules' stopped-agent threshold); moving: ≥ {speed:g}"
             + ("; unknown: no velocity (first annotation of a track)" if "unknown" in strata else "")
             + ". Per-bin tables and each stratum's share of the ECE: `results.json` (`calibration`).", ""]
    head = (["Group"] if grouped else []) + ["Model"] + strata
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    last = None
    for r in rows:
        if not results.get(r.slug):
            continue
        cells = [_cell(_summary(have[r.slug], s)) for s in strata]
        prefix = ([r.group if r.group != last else ""] if grouped else [])
        last = r.group
        lines.append("| " + " | ".join([*prefix, r.label, *cells]) + " |")
    return lines
