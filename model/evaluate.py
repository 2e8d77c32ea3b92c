"""Evaluate a trained run on the test role: metrics, per-sample arrays, figures, latency.

`evaluate_run(run_dir, seed=EVAL_SEED)` reads the run's resolved config, loads the selected
stage-2 model (`stage2/best.pt`), streams the test role through `model.metrics.MetricSuite`
(with every rule of the artifacts for the violation rates) and writes `eval/`:

- metrics.json: all metrics, the sample count, the evaluation seed (`eval_seed`), latency and
  throughput; with ``eval.calibrate="temperature"`` the NLL/ECE/entropy columns are those of the
  predictive distribution after post-hoc temperature scaling (``model.calibration``, T fitted on
  the validation role, recorded as ``posthoc_temperature``), and ``NLL_raw`` / ``ECE_raw`` keep
  the uncalibrated values; ``by_city`` repeats the main metrics per city; ``calibration``
  breaks the top-1 ECE (raw and after T) down by standstill / moving / city and confidence bin
  on the main metrics' samples (``model.calibration_breakdown``); ``prior_quality``
  (runs with a stage-1 prior) scores the prior's compliance probabilities on the validation rule
  labels (:func:`prior_quality`);
- per_sample.parquet: one row per test sample (:data:`PER_SAMPLE_DOC`), the input of the paired
  statistics of `model.stats` / `model.experiments`; its column means are the metrics;
- reliability.png (after calibration) and reliability_raw.png (before, when calibrated):
  accuracy vs confidence of the top-1 anchor (15 equal-width bins), the title saying which;
- bev_<reason>_<sample_idx>.png (``eval.n_qualitative`` of them): the raster dimmed, the ground
  truth, the posterior's and the prior's top-5 with their probabilities / compliance scores, the
  rule-violating anchors, a legend; samples chosen in turn by highest epistemic uncertainty, an
  active rule (most posterior mass on violators), largest prior-to-posterior change and at
  random (seeded), the reason in the name (``model.plots.choose_samples``). Choosing by the prior
  change runs the prior over the test role too (runs with a prior and figures only).

Cities: a model trained on one city (`data.train_city`) is evaluated on the *whole* test role,
so that the epistemic/aleatoric AUROC can separate the other city (OOD) from its own; the main
metrics are those of `data.test_city` when set (else of every test sample), `by_city` has both.

Determinism: evaluation is a function of (checkpoint, data, config, seed). Every pass that draws
Monte-Carlo noise (the test pass, the validation pass of the temperature fit, the prior's pass)
starts from its own generator state derived from `seed` (torch's global generator, forked, so
the caller's RNG is untouched). Heads with a seeded, batch-invariant
``predict(features, ..., seed=...)`` (HetSNGP: common random numbers shared by the batch) are
called through it with the evaluation seed (:func:`seeded_output`); the others draw no noise at
evaluation (SNGP mean field, softmax). Metrics agree across processes, torch thread counts and
batch sizes to float32 rounding (tests/model/test_eval_determinism.py).
"""

from __future__ import annotations

import contextlib
import inspect
import json
import math
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from model.api import Batch, ModelOutput
from model.calibration_breakdown import calibration_breakdown, motion_state, velocities
from model.config import Config, config_from_dict
from model.metrics import MetricSuite, UncertaintyStats, sort_modes
from model.runtime import DistInfo, atomic_write, atomic_write_json, resolve_device
from model.train import (
    Context,
    TrainingError,
    build_model,
    eval_loader,
    head_of,
    load_trained,
    open_artifacts,
    set_temperature,
    unwrap,
)

__all__ = ["EVAL_SEED", "PER_SAMPLE_DOC", "evaluate_run", "measure_latency", "measure_run_latency",
           "per_sample_metrics", "prior_quality", "read_per_sample", "seeded_output"]

#: Default evaluation seed (recorded as ``eval_seed`` in metrics.json).
EVAL_SEED = 0
#: Offsets of the seeded passes, so that no two passes share a noise stream.
_PASS_TEST, _PASS_VAL, _PASS_PRIOR = 0, 1, 2

PER_SAMPLE_DOC = {
    "sample_idx": "row of samples.parquet",
    "scene": "scene name (the bootstrap resamples scenes)",
    "city": "boston | singapore",
    "velocity": "agent speed at the current sample (m/s, samples.parquet), NaN where unknown (state_nan_mask)",
    "gt_class": "index of the ground-truth anchor",
    "top1": "index of the most probable anchor",
    "minADE_1": "ADE of the top-1 anchor (m)", "minADE_5": "min ADE over the top-5 anchors (m)",
    "minFDE_1": "FDE of the top-1 anchor (m)", "minFDE_5": "min FDE over the top-5 anchors (m)",
    "MissRate_5@2m": "1 iff every top-5 anchor is >= 2 m from the future at some step",
    "NLL": "-log max(p_gt, 1e-7), after the post-hoc temperature (if any)",
    "NLL_raw": "the same before the temperature",
    "RNK": "1-based rank of the ground-truth anchor",
    "conf": "top-1 probability after the temperature (float32)", "conf_raw": "before it",
    "NLL_motionT": "NLL after one temperature per motion state (standstill / moving / unknown speed), "
                   "each fitted on its validation samples (eval.calibrate = temperature only)",
    "conf_motionT": "top-1 probability after that per-motion-state temperature",
    "correct": "1 iff top1 == gt_class",
    "epistemic": "head's epistemic uncertainty (GP variance; 0 for CoverNet)",
    "aleatoric": "head's aleatoric uncertainty (expected entropy)",
    "mutual_information": "total minus aleatoric entropy (heads that report it)",
    "ood": "sample from the city the model was not trained on",
    "viol_top1/<r>": "1 iff the top-1 anchor violates rule r ('all' = any rule)",
    "viol_top5/<r>": "share of the top-5 anchors violating r",
    "viol_mass/<r>": "probability mass on anchors violating r",
    "active/<r>": "1 iff some anchor of the sample violates r (the rule constrains it)",
}


def load_run_config(run_dir: Path) -> Config:
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise TrainingError(f"{run_dir} is not a run directory (no config.json); "
                            "pass the --out folder of `shift-train run`")
    from model.runtime import first_line

    fix = (f"{path} is the resolved config `shift-train` writes beside a run: restore it, or re-train into a new "
           "--out")
    try:
        d = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise TrainingError(f"{path} is not valid JSON ({type(e).__name__}: {first_line(e)}); {fix}") from None
    if not isinstance(d, dict):
        raise TrainingError(f"{path} is not a JSON object (it holds a {type(d).__name__}); {fix}")
    return config_from_dict(d)


# ----------------------------------------------------------------------------- seeded passes

@contextlib.contextmanager
def seeded(seed: int, device: torch.device):
    """Run the block from torch's generator state ``manual_seed(seed)``; the caller's state is
    restored afterwards (CPU, and the device's CUDA generator)."""
    devices = [device.index or 0] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        yield


def _seeded_predict(model: nn.Module, task: str) -> tuple[Any, dict[str, Any]] | None:
    """``(head.predict, its keyword arguments but the seed)`` when the head has a seeded
    ``predict`` for ``task``, else None."""
    predict = getattr(head_of(model), "predict", None)
    if not callable(predict):
        return None
    params = inspect.signature(predict).parameters
    if "seed" not in params or ("task" not in params and task != "multiclass"):
        return None
    return predict, ({"task": task} if "task" in params else {})


def seeded_output(model: nn.Module, batch: Batch, task: str, seed: int) -> ModelOutput:
    """The model's prediction for ``batch``: through the head's seeded, batch-invariant
    ``predict(features, ..., seed=...)`` when the head has one (for this task), else the plain
    forward pass (MC noise from torch's global generator; run it inside :func:`seeded`)."""
    found = _seeded_predict(model, task)
    if found is None:
        return model(batch, task=task)
    predict, kw = found
    pred = predict(unwrap(model).features(batch), seed=seed, **kw)
    return pred.to_model_output() if hasattr(pred, "to_model_output") else pred


@torch.no_grad()
def measure_latency(model: nn.Module, batch: Batch, device: torch.device, repeats: int = 30,
                    warmup: int = 5) -> dict[str, float]:
    """Median wall time of one single-sample prediction (ms), and eval-batch throughput."""
    model.eval()
    one = Batch(**{k: v[:1] for k, v in batch.__dict__.items()}).to(device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    times = []
    with seeded(0, device):  # latency draws MC noise too: leave the caller's generator alone
        for i in range(warmup + repeats):
            sync()
            t0 = time.perf_counter()
            model(one, task="multiclass")
            sync()
            if i >= warmup:
                times.append((time.perf_counter() - t0) * 1e3)
        full = batch.to(device)
        sync()
        t0 = time.perf_counter()
        model(full, task="multiclass")
        sync()
        dt = time.perf_counter() - t0
    return {"latency_ms_per_sample": statistics.median(times),
            "throughput_samples_per_s": len(full) / dt if dt > 0 else float("nan")}


def measure_run_latency(run_dir: Path, device: str | None = None) -> dict[str, float]:
    """Single-sample latency of a trained run's model on its first test sample."""
    from model.data import ArtifactDataset

    cfg = load_run_config(Path(run_dir))
    dev = resolve_device(device or cfg.run.device)
    ds = ArtifactDataset(cfg.data.artifacts, cfg.eval.role, city=cfg.data.test_city or None)
    model = load_trained(cfg, Path(run_dir), dev, ds.anchors.shape[0])
    batch = ds.__getitems__(list(range(min(len(ds), cfg.data.eval_batch_size))))
    return measure_latency(model, batch, dev)


def _prior_path(run_dir: Path) -> Path | None:
    meta = json.loads((run_dir / "run.json").read_text()) if (run_dir / "run.json").exists() else {}
    prior_path = meta.get("prior")
    if not prior_path or not (Path(prior_path) / "prior.json").exists():
        return None
    return Path(prior_path)


def _prior_model(cfg: Config, run_dir: Path, num_anchors: int, device: torch.device) -> nn.Module | None:
    prior_path = _prior_path(run_dir)
    if prior_path is None:
        return None
    from model.priors import Prior, init_from_prior

    model = build_model(cfg, num_anchors)
    init_from_prior(model, Prior.load(prior_path), include_het=True)
    set_temperature(model, cfg.stage1.temperature)
    return model.to(device).eval()


def validation_log_probs(ctx: Context, model: nn.Module, cfg: Config,
                         seed: int = EVAL_SEED) -> tuple[torch.Tensor, torch.Tensor]:
    """``(log p [N, K], gt_class [N])`` of the model's predictive distribution on the validation
    role (the training city, as in training), for post-hoc calibration; seeded by ``seed``."""
    lp, y, _ = validation_pass(ctx, model, cfg, seed)
    return lp, y


@torch.no_grad()
def validation_pass(ctx: Context, model: nn.Module, cfg: Config,
                    seed: int = EVAL_SEED) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
    """:func:`validation_log_probs` and the validation samples' ``sample_idx`` [N]."""
    from model.data import ArtifactDataset

    ds = ArtifactDataset(cfg.data.artifacts, "val", city=cfg.data.train_city or None, fraction=1.0,
                         seed=cfg.run.seed)
    if len(ds) == 0:
        raise TrainingError(f"eval.calibrate={cfg.eval.calibrate!r} needs validation samples, but the val "
                            f"role of {cfg.data.artifacts} is empty; use --set eval.calibrate=none")
    lps, ys = [], []
    with seeded(seed + _PASS_VAL, ctx.device):
        for batch in eval_loader(ctx, ds):
            b = batch.to(ctx.device)
            out = seeded_output(model, b, "multiclass", seed + _PASS_VAL)
            lps.append(torch.log_softmax(out.logits.float(), -1).cpu())
            ys.append(b.gt_class.cpu())
    return torch.cat(lps), torch.cat(ys), ds.sample_idx.copy()


# ----------------------------------------------------------------------------- per-sample metrics

def _nll_conf(probs: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(NLL = -log max(p_y, 1e-7) in float64, top-1 confidence)`` of float32 ``probs [B, K]``;
    the confidence stays float32, as model.metrics.ECE bins it (in the confidence's own dtype)."""
    nll = -torch.log(probs.to(torch.float64).gather(1, y[:, None]).squeeze(1).clamp_min(1e-7))
    return nll, probs.amax(1)


@torch.no_grad()
def per_sample_metrics(probs: torch.Tensor, anchors: torch.Tensor, future: torch.Tensor,
                       gt_class: torch.Tensor, rule_labels: torch.Tensor | None = None,
                       rule_names: list[str] | tuple[str, ...] = (), k: int = 5,
                       miss_tolerance: float = 2.0) -> dict[str, np.ndarray]:
    """Per-sample values whose means are `model.metrics.MetricSuite`'s metrics (same ranking,
    ties and float64 distances): probs [B, K], anchors [K, T, 2], future [B, T, 2], gt_class [B],
    rule_labels [B, R, K] bool (True = complies) for ``rule_names``; ``conf``/``correct`` feed the
    ECE. Returns numpy arrays of length B (see :data:`PER_SAMPLE_DOC`)."""
    probs = probs.detach().float()
    y = gt_class.long()
    nll, conf = _nll_conf(probs, y)
    order = sort_modes(probs, k)  # [B, k]
    modes = anchors.to(probs.device, torch.float64)[order]  # [B, k, T, 2]
    d = torch.linalg.vector_norm(modes - future.to(torch.float64)[:, None], dim=-1)  # [B, k, T]
    ade, fde = d.mean(-1), d[..., -1]
    p64 = probs.to(torch.float64)
    p_y = probs.gather(1, y[:, None])
    idx = torch.arange(probs.shape[1], device=probs.device)[None]
    before = (probs > p_y) | ((probs == p_y) & (idx < y[:, None]))
    top1 = sort_modes(p64, 1).squeeze(1)
    out = {
        "gt_class": y, "top1": order[:, 0],
        "minADE_1": ade[:, 0], f"minADE_{k}": ade.amin(-1), "minFDE_1": fde[:, 0], f"minFDE_{k}": fde.amin(-1),
        f"MissRate_{k}@{miss_tolerance:g}m": (d.amax(-1) >= miss_tolerance).all(-1).to(torch.float64),
        "NLL": nll, "RNK": 1.0 + before.sum(1).to(torch.float64),
        "conf": conf, "correct": (top1 == y).to(torch.float64),
    }
    if rule_labels is not None and rule_labels.shape[1] > 0:
        comp = torch.cat([rule_labels, rule_labels.all(1, keepdim=True)], 1).bool()  # [B, R+1, K]
        viol = (~comp).to(torch.float64)
        v_top = viol.gather(2, order[:, None, :].expand(-1, viol.shape[1], -1))  # [B, R+1, k]
        mass = (viol * p64[:, None]).sum(2)
        active = (~comp).any(2).to(torch.float64)
        for j, name in enumerate([*rule_names, "all"]):
            out[f"viol_top1/{name}"] = v_top[:, j, 0]
            out[f"viol_top{k}/{name}"] = v_top[:, j].mean(1)
            out[f"viol_mass/{name}"] = mass[:, j]
            out[f"active/{name}"] = active[:, j]
    return {key: v.cpu().numpy() for key, v in out.items()}


def _write_parquet(path: Path, columns: dict[str, np.ndarray]) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table({k: pa.array(v) for k, v in columns.items()})
    atomic_write(path, lambda f: pq.write_table(table, f))


def read_per_sample(path: Path) -> dict[str, np.ndarray]:
    """`eval/per_sample.parquet` (or a run directory) as {column: numpy array}."""
    import pyarrow.parquet as pq

    path = Path(path)
    if path.is_dir():
        path = path / "eval" / "per_sample.parquet"
    table = pq.read_table(path)
    return {name: table[name].to_numpy(zero_copy_only=False) for name in table.column_names}


def city_summary(cols: dict[str, np.ndarray], keep: np.ndarray | None = None) -> dict[str, float]:
    """Means of the per-sample table metrics (and the ECE) over the rows ``keep`` (default all)."""
    from model.stats import ece

    keep = np.ones(len(cols["NLL"]), dtype=bool) if keep is None else keep
    out: dict[str, float] = {"n_samples": int(keep.sum())}
    for key in ("minADE_1", "minADE_5", "minFDE_1", "NLL", "NLL_raw", "RNK", "viol_top1/all"):
        if key in cols:
            out[key] = float(np.mean(cols[key][keep])) if keep.any() else math.nan
    sub = {k: cols[k][keep] for k in ("conf", "conf_raw", "correct")}
    out["ECE"], out["ECE_raw"] = ece(sub, "conf"), ece(sub, "conf_raw")
    return out


# ----------------------------------------------------------------------------- prior quality

def _row_auroc(q: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Per-row AUROC of scores q [N, K] for binary labels y [N, K] (average ranks for ties);
    NaN for rows with one class only."""
    from scipy.stats import rankdata

    ranks = rankdata(q, axis=1)
    pos = y.sum(1).astype(np.float64)
    neg = y.shape[1] - pos
    with np.errstate(invalid="ignore", divide="ignore"):
        auc = ((ranks * y).sum(1) - pos * (pos + 1) / 2) / (pos * neg)
    auc[(pos == 0) | (neg == 0)] = np.nan
    return auc


def prior_scores(q: np.ndarray, labels: np.ndarray, rule_names: list[str]) -> dict[str, float]:
    """Quality of compliance probabilities q [N, K] against rule labels [N, R, K] (True =
    complies), for every rule and for "all" (the AND of the rules):

    - ``brier/<r>``: mean (q − 1[complies])² over every (sample, anchor);
    - ``auroc/<r>``: AUROC of q for compliance, pooled over the anchors of the samples where r is
      active (some anchor violates it; elsewhere every anchor complies and there is nothing to rank);
    - ``auroc_within/<r>``: the mean over those samples of the per-sample AUROC (does the prior
      rank this scene's compliant anchors above its violating ones?);
    - ``brier_active/<r>``, ``active/<r>``: the Brier score on those samples, their share.
    """
    from sklearn.metrics import roc_auc_score

    comp = np.concatenate([labels, labels.all(1, keepdims=True)], 1)
    q = q.astype(np.float64)
    out: dict[str, float] = {}
    for j, name in enumerate([*rule_names, "all"]):
        y = comp[:, j]
        active = (~y).any(1)
        out[f"active/{name}"] = float(active.mean())
        out[f"brier/{name}"] = float(np.mean((q - y) ** 2))
        qa, ya = q[active], y[active]
        both = 0 < ya.sum() < ya.size
        out[f"brier_active/{name}"] = float(np.mean((qa - ya) ** 2)) if active.any() else math.nan
        out[f"auroc/{name}"] = float(roc_auc_score(ya.ravel(), qa.ravel())) if both else math.nan
        within = _row_auroc(qa, ya) if active.any() else np.array([math.nan])
        out[f"auroc_within/{name}"] = float(np.nanmean(within)) if np.isfinite(within).any() else math.nan
    return out


@torch.no_grad()
def prior_quality(cfg: Config, run_dir: Path, device: torch.device, seed: int = EVAL_SEED,
                  rule_names: list[str] | None = None) -> dict[str, Any] | None:
    """:func:`prior_scores` of the run's stage-1 prior on the validation role (its training city),
    or None for a run without a prior. Cached beside the prior (``prior_quality.json``, keyed by
    the dataset id, the city and the seed), so rows sharing a prior compute it once."""
    from model.data import ArtifactDataset

    prior_path = _prior_path(Path(run_dir))
    if prior_path is None:
        return None
    manifest = open_artifacts(cfg)
    names = rule_names if rule_names is not None else [r["id"] for r in manifest.get("rules", [])]
    key = {"dataset_id": manifest.get("dataset_id"), "city": cfg.data.train_city, "eval_seed": seed,
           "rules": names}
    cache = prior_path.parent / "prior_quality.json"
    if cache.exists():
        with contextlib.suppress(json.JSONDecodeError, KeyError):
            got = json.loads(cache.read_text())
            if got["key"] == key:
                return got["metrics"]
    ds = ArtifactDataset(cfg.data.artifacts, "val", rules=names or None, city=cfg.data.train_city or None,
                         fraction=1.0, seed=cfg.run.seed)
    model = _prior_model(cfg, Path(run_dir), ds.anchors.shape[0], device)
    ctx = Context(cfg, device, DistInfo(), None, False)
    qs, labels = [], []
    with seeded(seed + _PASS_PRIOR, device):
        for batch in eval_loader(ctx, ds):
            b = batch.to(device)
            qs.append(seeded_output(model, b, "multilabel", seed + _PASS_PRIOR).probs.float().cpu().numpy())
            labels.append(batch.rule_labels.numpy())
    metrics = prior_scores(np.concatenate(qs), np.concatenate(labels), names)
    metrics["n_samples"] = len(ds)
    atomic_write_json(cache, {"key": key, "metrics": metrics})
    return metrics


# ----------------------------------------------------------------------------- evaluation

def _scenes(root: Path, sample_idx: np.ndarray) -> np.ndarray:
    """Scene name of every sample (samples.parquet's optional ``scene_name``; else the token's
    own index, i.e. every sample its own cluster)."""
    from model.data.dataset import sample_columns

    cols = sample_columns(root, sample_idx, ("scene_name",))
    return cols.get("scene_name", sample_idx).astype(str)


def evaluate_run(run_dir: Path, *, role: str | None = None, n_qualitative: int | None = None,
                 device: str | None = None, artifacts: str | None = None, seed: int = EVAL_SEED,
                 batch_size: int | None = None, out_dir: Path | None = None,
                 progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Evaluate the selected model of `run_dir`; returns (and writes) OUT/metrics.json and
    OUT/per_sample.parquet (OUT = ``out_dir`` or RUN_DIR/eval). ``seed`` seeds every MC pass;
    ``batch_size`` overrides ``data.eval_batch_size``; ``progress(done, total)`` is called after
    each test batch."""
    from model.data import ArtifactDataset
    from model.plots import bev_figure, choose_samples, prior_change, reliability_diagram

    run_dir = Path(run_dir)
    cfg = load_run_config(run_dir)
    if artifacts:
        cfg.data.artifacts = artifacts
    if device:
        cfg.run.device = device
    if batch_size:
        cfg.data.eval_batch_size = int(batch_size)
    role = role or cfg.eval.role
    n_q = cfg.eval.n_qualitative if n_qualitative is None else n_qualitative
    manifest = open_artifacts(cfg)
    dev = resolve_device(cfg.run.device)
    ctx = Context(cfg, dev, DistInfo(), None, False)
    rule_names = [r["id"] for r in manifest.get("rules", [])]
    train_city, subset_city = cfg.data.train_city, cfg.data.test_city
    # trained on one city: evaluate every test sample (the other city is the OOD set of the AUROC)
    load_city = None if train_city else (subset_city or None)
    ds = ArtifactDataset(cfg.data.artifacts, role, rules=rule_names or None, city=load_city,
                         fraction=1.0, seed=cfg.run.seed)
    cities = ds.samples["city"].to_numpy(zero_copy_only=False).astype(str)
    scenes = _scenes(Path(cfg.data.artifacts), ds.sample_idx)
    in_subset = (cities == subset_city) if subset_city else np.ones(len(ds), dtype=bool)
    if not in_subset.any():
        raise TrainingError(f"the {role} role of {cfg.data.artifacts} has no samples in {subset_city}")
    anchors = ds.anchors
    model = load_trained(cfg, run_dir, dev, anchors.shape[0])
    suite = MetricSuite(anchors, rule_names=rule_names)
    temperature = 1.0
    raw_suite = None
    motion_t: dict[str, float] | None = None  # one temperature per motion state (model.calibration)
    if cfg.eval.calibrate == "temperature":
        from model.calibration import fit_group_temperatures, fit_temperature

        lp_val, y_val, idx_val = validation_pass(ctx, model, cfg, seed)
        temperature = fit_temperature(lp_val, y_val)
        root = Path(cfg.data.artifacts)
        motion_t = fit_group_temperatures(lp_val, y_val, motion_state(velocities(root, idx_val)))
        test_motion = motion_state(velocities(root, ds.sample_idx))
        raw_suite = MetricSuite(anchors)
    unc = UncertaintyStats()
    out_dir = Path(out_dir) if out_dir is not None else run_dir / "eval"
    # figures: the prior's compliance scores on every test batch give the prior-to-posterior change
    # that :func:`model.plots.choose_samples` ranks by (its own forked generator: the test pass's
    # noise, hence every metric, is untouched); the samples are chosen after the pass
    prior_model = None
    if n_q > 0:
        with seeded(seed + _PASS_PRIOR, dev):
            prior_model = _prior_model(cfg, run_dir, anchors.shape[0], dev)
    changes: list[np.ndarray] = []
    columns: dict[str, list[np.ndarray]] = {}
    first_batch = None
    pos = 0
    with torch.no_grad(), seeded(seed + _PASS_TEST, dev):
        for batch in eval_loader(ctx, ds):
            first_batch = first_batch or batch
            b = batch.to(dev)
            out = seeded_output(model, b, "multiclass", seed + _PASS_TEST)
            raw_probs = out.probs.float()
            probs = raw_probs
            if raw_suite is not None:
                probs = torch.softmax(torch.log_softmax(out.logits.float(), -1) / temperature, -1)
            epi, ale = out.epistemic.float(), out.aleatoric.float()
            ood = (b.city_is_boston != (train_city == "boston")) if train_city else None
            rows = torch.from_numpy(in_subset[pos:pos + len(b)]).to(dev)
            if rows.any():
                sel = rows if not rows.all() else slice(None)
                if raw_suite is not None:
                    raw_suite.update(raw_probs[sel], b.future[sel], b.gt_class[sel])
                suite.update(probs[sel], b.future[sel], b.gt_class[sel], rule_labels=b.rule_labels[sel],
                             epistemic=epi[sel], aleatoric=ale[sel], ood=None if ood is None else ood[sel])
            ood_all = ood if ood is not None else torch.zeros_like(epi, dtype=torch.bool)
            unc.update(epi, ale, ood_all)
            ps = per_sample_metrics(probs, anchors, b.future, b.gt_class, b.rule_labels, rule_names)
            if raw_suite is None:  # no temperature: the raw columns are the same
                ps["NLL_raw"], ps["conf_raw"] = ps["NLL"], ps["conf"]
            else:
                ps["NLL_raw"], ps["conf_raw"] = (t.cpu().numpy() for t in _nll_conf(raw_probs, b.gt_class.long()))
            if motion_t is not None:
                from model.calibration import apply_group_temperatures

                pm = apply_group_temperatures(torch.log_softmax(out.logits.float(), -1),
                                              test_motion[pos:pos + len(b)], motion_t)
                ps["NLL_motionT"], ps["conf_motionT"] = (t.cpu().numpy() for t in _nll_conf(pm, b.gt_class.long()))
            ps["epistemic"], ps["aleatoric"] = epi.cpu().numpy(), ale.cpu().numpy()
            if "mutual_information" in out.details:
                ps["mutual_information"] = out.details["mutual_information"].float().cpu().numpy()
            ps["ood"] = ood_all.cpu().numpy()
            for key, v in ps.items():
                columns.setdefault(key, []).append(v)
            if prior_model is not None:
                with seeded(seed + _PASS_PRIOR, dev):
                    q = seeded_output(prior_model, b, "multilabel", seed + _PASS_PRIOR).probs.float()
                changes.append(prior_change(q.cpu().numpy(), probs.cpu().numpy()))
            pos += len(b)
            if progress is not None:
                progress(pos, len(ds))
    per_sample = {"sample_idx": ds.sample_idx.copy(), "scene": scenes, "city": cities,
                  "velocity": velocities(Path(cfg.data.artifacts), ds.sample_idx),
                  **{k: np.concatenate(v) for k, v in columns.items()}}
    metrics = suite.compute()
    if train_city:  # the AUROC separates the other city from the training city over all samples
        both = unc.compute()
        metrics["auroc_epistemic"], metrics["auroc_aleatoric"] = both["auroc_epistemic"], both["auroc_aleatoric"]
    metrics["posthoc_temperature"] = temperature
    if raw_suite is not None:
        raw = raw_suite.compute()
        metrics["NLL_raw"], metrics["ECE_raw"] = raw["NLL"], raw["ECE"]
    if motion_t is not None:
        from model.stats import ece as ece_of_columns

        sub = {k: per_sample[k][in_subset] for k in ("conf_motionT", "correct", "NLL_motionT")}
        metrics["motion_temperatures"] = motion_t
        metrics["NLL_motionT"] = float(sub["NLL_motionT"].mean())
        metrics["ECE_motionT"] = ece_of_columns(sub, "conf_motionT")
    metrics["n_samples"] = int(in_subset.sum())
    metrics["n_evaluated"] = pos
    metrics["eval_seed"] = seed
    metrics["seeded_head_api"] = _seeded_predict(model, "multiclass") is not None
    metrics["by_city"] = {c: city_summary(per_sample, cities == c) for c in sorted(set(cities))}
    metrics["calibration"] = calibration_breakdown({k: v[in_subset] for k, v in per_sample.items()},
                                                   temperature=temperature)
    quality = prior_quality(cfg, run_dir, dev, seed, rule_names)
    if quality is not None:
        metrics["prior_quality"] = quality
    _write_parquet(out_dir / "per_sample.parquet", per_sample)
    metrics.update(measure_latency(model, first_batch, dev))
    reliability_diagram(suite.ece.reliability(), out_dir / "reliability.png", title=f"{cfg.model.name} ({role})",
                        ece=metrics["ECE"], temperature=temperature if raw_suite is not None else None)
    if raw_suite is not None:
        reliability_diagram(raw_suite.ece.reliability(), out_dir / "reliability_raw.png",
                            title=f"{cfg.model.name} ({role})", ece=metrics["ECE_raw"])
    figures = _figures(cfg, model, prior_model, ds, manifest, per_sample, changes, rule_names, role=role,
                       n=n_q, seed=seed, temperature=temperature if raw_suite is not None else None,
                       device=dev, out_dir=out_dir, draw=bev_figure, choose=choose_samples)
    metrics["figures"] = figures
    metrics["role"] = role
    atomic_write_json(out_dir / "metrics.json", metrics)
    return metrics



@torch.no_grad()
def _figures(cfg: Config, model: nn.Module, prior_model: nn.Module | None, ds, manifest: dict[str, Any],
             per_sample: dict[str, np.ndarray], changes: list[np.ndarray], rule_names: list[str], *,
             role: str, n: int, seed: int, temperature: float | None, device: torch.device, out_dir: Path,
             draw, choose) -> list[str]:
    """The BEV figures of the ``n`` samples :func:`model.plots.choose_samples` picks from the
    evaluation's per-sample values (epistemic, ``active/all``, ``viol_mass/all``, the
    prior-to-posterior change); file ``bev_<reason>_<sample_idx>.png``. The chosen rows are
    predicted again as one batch with the test pass's seed (seeded heads are batch-invariant,
    the others draw no noise), so the figure shows the evaluation's probabilities."""
    if n <= 0 or len(ds) == 0:
        return []
    epi = np.asarray(per_sample["epistemic"], dtype=np.float64)
    picks = choose(n, n_total=len(ds), epistemic=epi, rule_active=per_sample.get("active/all"),
                   rule_mass=per_sample.get("viol_mass/all"),
                   prior_change=np.concatenate(changes) if changes else None, seed=seed)
    if not picks:
        return []
    rows = [p.position for p in picks]
    batch = ds.batch(rows)
    b = batch.to(device)
    with seeded(seed + _PASS_TEST, device):
        out = seeded_output(model, b, "multiclass", seed + _PASS_TEST)
    probs = (out.probs.float() if temperature is None
             else torch.softmax(torch.log_softmax(out.logits.float(), -1) / temperature, -1)).cpu().numpy()
    prior = None
    if prior_model is not None:
        with seeded(seed + _PASS_PRIOR, device):
            prior = seeded_output(prior_model, b, "multilabel", seed + _PASS_PRIOR).probs.float().cpu().numpy()
    spread = np.isfinite(epi).any() and np.nanmax(epi) > np.nanmin(epi)
    anchors = ds.anchors.numpy()
    names = []
    for j, pick in enumerate(picks):
        e = float(epi[pick.position])
        quantile = float((np.sum(epi < e) + 0.5 * np.sum(epi == e)) / len(epi)) if spread else None
        sample_idx = int(batch.sample_idx[j])
        path = out_dir / f"bev_{pick.reason}_{sample_idx}.png"
        image = (batch.image[j].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        draw(image, manifest.get("raster", {}), anchors, batch.future[j].numpy(), probs[j], path,
             prior_probs=None if prior is None else prior[j],
             rule_labels=batch.rule_labels[j].numpy() if rule_names else None, rule_names=rule_names,
             epistemic=e, aleatoric=float(per_sample["aleatoric"][pick.position]), epistemic_quantile=quantile,
             top=cfg.eval.top_anchors, reason=pick.detail,
             title=f"{cfg.model.name} ({role}) · sample {sample_idx} · {per_sample['city'][pick.position]}")
        names.append(path.name)
    return names
