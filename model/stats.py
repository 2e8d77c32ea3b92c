"""Paired statistics: is a model's metric different from a reference model's (SNGP_U)?

Two intervals for the mean difference ``Δ = metric(model) − metric(reference)``, both paired:

* **over seeds** (:func:`paired_seed_interval`): the per-seed differences ``d_s`` (model and
  reference trained with the same seed ``s``, evaluated on the same test samples) get a t-based
  interval ``mean(d) ± t_{1−α/2, S−1} · sd(d)/√S``. It measures training randomness for this
  test set; the unpaired Welch interval (:func:`unpaired_seed_interval`) is kept for comparison.
* **over test samples** (:func:`paired_bootstrap`): the test set is resampled ``reps`` times
  with a fixed seed (the *same* resample for both models and every seed), the statistic is
  computed per seed on the resample and averaged over seeds, and the 2.5 / 97.5 % percentiles of
  the differences form the interval. It measures how much the result would move on another draw
  of test data. With ``clusters`` (e.g. the scene of every sample) whole clusters are resampled
  (samples of one scene are correlated, so resampling them one by one is too optimistic).

A difference is *resolved* when its interval excludes 0. The *detectable difference* of an
interval is its half-width (a true difference of that size is resolved about half the time;
``(z_{.975} + z_{.8}) / z_{.975} ≈ 1.43`` times it with 80 % power), reported relative to the
reference mean.

Statistics (:data:`STATISTICS`): ``mean`` of a per-sample column (minADE, NLL, rule
violations...), and ``ece`` (15-bin top-1 ECE from per-sample confidence and correctness,
:class:`model.metrics.ECE`'s definition) for metrics that are not means of per-sample values.
Everything is computed on multiplicity matrices ``c [reps, N]`` (how often sample n is drawn in
resample b), so the statistic of every resample is one matrix product.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np

__all__ = [
    "Interval",
    "REPS",
    "STATISTICS",
    "bootstrap_counts",
    "detectable_difference",
    "ece",
    "ece_statistic",
    "mean_statistic",
    "paired_bootstrap",
    "paired_seed_interval",
    "t_interval",
    "unpaired_seed_interval",
]

LEVEL = 0.95
REPS = 2000
BOOT_SEED = 0


@dataclass(frozen=True)
class Interval:
    """A point estimate with a confidence interval ``[low, high]`` from ``n`` units."""

    estimate: float
    low: float
    high: float
    n: int
    method: str
    level: float = LEVEL

    @property
    def resolved(self) -> bool:
        """True when the interval excludes 0 (NaN intervals are never resolved)."""
        return bool(self.low > 0 or self.high < 0)

    @property
    def half_width(self) -> float:
        return (self.high - self.low) / 2

    def relative_half_width(self, reference: float) -> float:
        """Half-width as a fraction of ``|reference|`` (the detectable relative difference)."""
        return self.half_width / abs(reference) if reference else math.nan

    def to_dict(self) -> dict:
        return {**asdict(self), "resolved": self.resolved, "half_width": self.half_width}


def _t_quantile(p: float, df: int) -> float:
    from scipy.stats import t

    return float(t.ppf(p, df))


def t_interval(values: Sequence[float], level: float = LEVEL, method: str = "t") -> Interval:
    """``mean ± t_{(1+level)/2, n−1} · sd/√n`` (sample sd, ddof = 1); NaN bounds for n < 2."""
    v = np.asarray(values, dtype=np.float64)
    v = v[~np.isnan(v)]
    n = int(v.size)
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, 0, method, level)
    m = float(v.mean())
    if n < 2:
        return Interval(m, math.nan, math.nan, n, method, level)
    hw = _t_quantile((1 + level) / 2, n - 1) * float(v.std(ddof=1)) / math.sqrt(n)
    return Interval(m, m - hw, m + hw, n, method, level)


def paired_seed_interval(model: Sequence[float], reference: Sequence[float], level: float = LEVEL) -> Interval:
    """t interval of the per-seed differences ``model[s] − reference[s]`` (same seeds, in order)."""
    a, b = np.asarray(model, dtype=np.float64), np.asarray(reference, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"paired seeds need equal lengths, got {a.shape} and {b.shape}")
    return t_interval(a - b, level, "paired t over seeds")


def unpaired_seed_interval(model: Sequence[float], reference: Sequence[float], level: float = LEVEL) -> Interval:
    """Welch's t interval of ``mean(model) − mean(reference)`` ignoring the pairing."""
    a, b = np.asarray(model, dtype=np.float64), np.asarray(reference, dtype=np.float64)
    na, nb = a.size, b.size
    m = float(a.mean() - b.mean())
    if na < 2 or nb < 2:
        return Interval(m, math.nan, math.nan, min(na, nb), "Welch t", level)
    va, vb = a.var(ddof=1) / na, b.var(ddof=1) / nb
    se = math.sqrt(va + vb)
    df = (va + vb) ** 2 / (va ** 2 / (na - 1) + vb ** 2 / (nb - 1)) if se > 0 else float(min(na, nb) - 1)
    hw = _t_quantile((1 + level) / 2, df) * se
    return Interval(m, m - hw, m + hw, min(na, nb), "Welch t", level)


# ------------------------------------------------------------------------------------ bootstrap

def bootstrap_counts(n: int, reps: int = REPS, seed: int = BOOT_SEED,
                     clusters: Sequence | np.ndarray | None = None) -> np.ndarray:
    """Multiplicities ``c [reps, n]`` (float64) of ``reps`` bootstrap resamples of ``n`` samples.

    Without ``clusters`` every resample draws n samples with replacement; with ``clusters``
    (one label per sample) it draws as many clusters as there are, with replacement, and takes
    every sample of each drawn cluster. Depends only on (n, reps, seed, clusters).
    """
    rng = np.random.default_rng(seed)
    if clusters is None:
        idx = rng.integers(0, n, size=(reps, n))
        c = np.zeros((reps, n), dtype=np.float64)
        np.add.at(c, (np.arange(reps)[:, None], idx), 1.0)
        return c
    labels = np.asarray(clusters)
    if labels.shape != (n,):
        raise ValueError(f"clusters must have one label per sample ({n}), got shape {labels.shape}")
    _, inverse = np.unique(labels, return_inverse=True)
    g = int(inverse.max()) + 1
    idx = rng.integers(0, g, size=(reps, g))
    cg = np.zeros((reps, g), dtype=np.float64)
    np.add.at(cg, (np.arange(reps)[:, None], idx), 1.0)
    return cg[:, inverse]


Statistic = Callable[[np.ndarray, dict[str, np.ndarray]], np.ndarray]


def mean_statistic(column: str) -> Statistic:
    """Weighted mean of a per-sample column: ``(c @ x) / c.sum(1)`` for weights ``c [B, N]``."""

    def stat(c: np.ndarray, cols: dict[str, np.ndarray]) -> np.ndarray:
        x = np.asarray(cols[column], dtype=np.float64)
        keep = ~np.isnan(x)
        if keep.all():
            return (c @ x) / c.sum(1)
        return (c[:, keep] @ x[keep]) / c[:, keep].sum(1)

    return stat


def ece_statistic(conf: str = "conf", correct: str = "correct", n_bins: int = 15) -> Statistic:
    """Top-1 ECE of weighted samples, ``Σ_b |Σ_n c_n (acc_n − conf_n) 1[n ∈ b]| / Σ_n c_n``
    (empty bins add nothing), binned exactly as :class:`model.metrics.ECE` (``ECE.bin_index``:
    right-closed bins, compared in the confidence's own dtype, so keep float32 confidences
    float32)."""

    def stat(c: np.ndarray, cols: dict[str, np.ndarray]) -> np.ndarray:
        import torch

        from model.metrics import ECE

        raw = np.asarray(cols[conf])
        raw = raw if raw.dtype in (np.float32, np.float64) else raw.astype(np.float64)
        # torch needs a writable array (per_sample.parquet columns are read-only views)
        b = ECE.bin_index(torch.from_numpy(np.require(raw, requirements=["C", "W"])), n_bins).numpy()
        p = raw.astype(np.float64)
        a = np.asarray(cols[correct], dtype=np.float64)
        onehot = np.zeros((p.size, n_bins))
        onehot[np.arange(p.size), b] = 1.0
        gap = c @ (onehot * (a - p)[:, None])  # [B, bins]
        return np.abs(gap).sum(1) / c.sum(1)

    return stat


STATISTICS: dict[str, Callable[..., Statistic]] = {"mean": mean_statistic, "ece": ece_statistic}


def ece(cols: dict[str, np.ndarray], conf: str = "conf", correct: str = "correct", n_bins: int = 15) -> float:
    """The plain (unweighted) ECE of per-sample columns, :func:`ece_statistic` with all weights 1;
    NaN for no samples."""
    n = len(cols[conf])
    return float(ece_statistic(conf, correct, n_bins)(np.ones((1, n)), cols)[0]) if n else math.nan


def paired_bootstrap(model: Sequence[dict[str, np.ndarray]], reference: Sequence[dict[str, np.ndarray]],
                     statistic: Statistic, *, reps: int = REPS, seed: int = BOOT_SEED,
                     clusters: Sequence | np.ndarray | None = None, level: float = LEVEL,
                     counts: np.ndarray | None = None) -> Interval:
    """Percentile interval of ``mean_s stat(model_s) − mean_s stat(reference_s)`` over resamples.

    ``model`` / ``reference``: one dict of per-sample columns per seed (same seeds, in order),
    every column aligned to the same N test samples (same order). Each resample ``b`` weights
    the samples by ``counts[b]`` (:func:`bootstrap_counts`, shared by both models and all seeds);
    the statistic is computed per seed and averaged over seeds. The estimate is the difference on
    the original samples (all weights 1).
    """
    if len(model) != len(reference) or not model:
        raise ValueError(f"need the same, non-zero number of seeds, got {len(model)} and {len(reference)}")
    n = len(next(iter(model[0].values())))
    for run in (*model, *reference):
        for k, v in run.items():
            if len(v) != n:
                raise ValueError(f"column {k!r} has {len(v)} samples, expected {n} (align the test samples)")
    c = bootstrap_counts(n, reps, seed, clusters) if counts is None else counts
    ones = np.ones((1, n))
    diff = np.zeros(c.shape[0])
    est = 0.0
    for m_run, r_run in zip(model, reference, strict=True):
        diff += statistic(c, m_run) - statistic(c, r_run)
        est += float(statistic(ones, m_run)[0] - statistic(ones, r_run)[0])
    diff /= len(model)
    est /= len(model)
    alpha = 1 - level
    lo, hi = np.quantile(diff, [alpha / 2, 1 - alpha / 2]) if np.isfinite(diff).all() else (math.nan, math.nan)
    unit = "scenes" if clusters is not None else "samples"
    return Interval(est, float(lo), float(hi), n, f"paired bootstrap over test {unit}", level)


def detectable_difference(intervals: Sequence[Interval], reference: float) -> float:
    """The largest relative half-width among ``intervals`` (the difference both can resolve)."""
    vals = [i.relative_half_width(reference) for i in intervals]
    vals = [v for v in vals if not math.isnan(v)]
    return max(vals) if vals else math.nan
