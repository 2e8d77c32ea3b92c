"""Evaluate a trained run on the test role: metrics, per-sample arrays, figures, latency.

`evaluate_run(run_dir, seed=EVAL_SEED)` reads the run's resolved config, loads the selected
stage-2 model (`stage2/best.pt`), streams the test role through `model.metrics.MetricSuite`
(with every rule of the artifacts for the violation rates) and writes `eval/`:

- metrics.json: all metrics, the sample count, the evaluation seed (`eval_seed`), latency and
  throughput; with ``eval.calibrate="temperature"`` the columns computed from the probabilities
  (NLL, ECE, confidence, rule-violation mass) are those of the predictive distribution after
  post-hoc temperature scaling (``model.calibration``, T fitted on the validation role, recorded
  as ``posthoc_temperature``), and ``NLL_raw`` / ``ECE_raw`` keep the uncalibrated values; the
  uncertainty columns (aleatoric, epistemic, mutual information) are the head's raw outputs, not
  temperature-scaled; ``by_city`` repeats the main metrics per city; ``calibration`` breaks the
  top-1 ECE (raw and after T) down by standstill / moving / city and confidence bin on the main
  metrics' samples (``model.calibration_breakdown``); ``prior_quality``
  (runs with a stage-1 prior) scores the prior's compliance probabilities on the validation rule
  labels (``model.prior_quality``);
- per_sample.parquet: one row per test sample (``model.per_sample.PER_SAMPLE_DOC``), the input of the paired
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
the caller's RNG is untouched). Every built-in head has a seeded, batch-invariant
``predict(features, ..., seed=...)`` and is called through it with the evaluation seed
(``model.eval_passes.seeded_output``; a head without one gets the plain forward inside the
seeded generator): HetSNGP's common random numbers, shared by the batch, feed its probabilities
and decomposition; SNGP's MC draws feed only its aleatoric / mutual information (its
probabilities are the mean field by default); the softmax head draws nothing. Metrics agree
across processes, torch thread counts and batch sizes to float32 rounding
(tests/model/test_eval_determinism.py).

This module runs the evaluation (:func:`evaluate_run`, the figures, latency); the seeded passes
are ``model.eval_passes``, the per-sample table ``model.per_sample``, the prior's scores
``model.prior_quality`` (their public names are re-exported here).
"""


from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from model.api import Batch
from model.calibration import apply_temperature
from model.calibration_breakdown import calibration_breakdown, motion_state, velocities
from model.checkpoint import load_trained
from model.config import Config
from model.eval_passes import (
    EVAL_SEED,
    PASS_PRIOR,
    PASS_TEST,
    load_prior_model,
    load_run_config,
    seeded,
    seeded_output,
    seeded_predict,
    validation_log_probs,
    validation_pass,
)
from model.metrics import MetricSuite, UncertaintyStats
from model.per_sample import (
    PER_SAMPLE_DOC,
    city_summary,
    nll_conf,
    per_sample_metrics,
    read_per_sample,
    write_per_sample,
)
from model.prior_quality import prior_quality, prior_scores
from model.runtime import DistInfo, atomic_write_json, resolve_device
from model.training.context import Context, eval_loader, open_artifacts
from model.training.errors import TrainingError

# re-exported (their modules: model.eval_passes, model.per_sample, model.prior_quality)
__all__ = ["EVAL_SEED", "PER_SAMPLE_DOC", "city_summary", "evaluate_run", "load_run_config", "measure_latency",
           "measure_run_latency", "per_sample_metrics", "prior_quality", "prior_scores", "read_per_sample", "seeded",
           "seeded_output", "validation_log_probs", "validation_pass"]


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
        with seeded(seed + PASS_PRIOR, dev):
            prior_model = load_prior_model(cfg, run_dir, anchors.shape[0], dev)
    changes: list[np.ndarray] = []
    columns: dict[str, list[np.ndarray]] = {}
    first_batch = None
    pos = 0
    with torch.no_grad(), seeded(seed + PASS_TEST, dev):
        for batch in eval_loader(ctx, ds):
            first_batch = first_batch or batch
            b = batch.to(dev)
            out = seeded_output(model, b, "multiclass", seed + PASS_TEST)
            raw_probs = out.probs.float()
            probs = raw_probs
            if raw_suite is not None:
                probs = apply_temperature(torch.log_softmax(out.logits.float(), -1), temperature)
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
                ps["NLL_raw"], ps["conf_raw"] = (t.cpu().numpy() for t in nll_conf(raw_probs, b.gt_class.long()))
            if motion_t is not None:
                from model.calibration import apply_group_temperatures

                pm = apply_group_temperatures(torch.log_softmax(out.logits.float(), -1),
                                              test_motion[pos:pos + len(b)], motion_t)
                ps["NLL_motionT"], ps["conf_motionT"] = (t.cpu().numpy() for t in nll_conf(pm, b.gt_class.long()))
            ps["epistemic"], ps["aleatoric"] = epi.cpu().numpy(), ale.cpu().numpy()
            if "mutual_information" in out.details:
                ps["mutual_information"] = out.details["mutual_information"].float().cpu().numpy()
            ps["ood"] = ood_all.cpu().numpy()
            for key, v in ps.items():
                columns.setdefault(key, []).append(v)
            if prior_model is not None:
                with seeded(seed + PASS_PRIOR, dev):
                    q = seeded_output(prior_model, b, "multilabel", seed + PASS_PRIOR).probs.float()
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
    metrics["seeded_head_api"] = seeded_predict(model, "multiclass") is not None
    metrics["by_city"] = {c: city_summary(per_sample, cities == c) for c in sorted(set(cities))}
    metrics["calibration"] = calibration_breakdown({k: v[in_subset] for k, v in per_sample.items()},
                                                   temperature=temperature)
    quality = prior_quality(cfg, run_dir, dev, seed, rule_names)
    if quality is not None:
        metrics["prior_quality"] = quality
    write_per_sample(out_dir / "per_sample.parquet", per_sample)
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
    predicted again as one batch with the test pass's seed (every built-in head's seeded
    ``predict`` is batch-invariant), so the figure shows the evaluation's probabilities."""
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
    with seeded(seed + PASS_TEST, device):
        out = seeded_output(model, b, "multiclass", seed + PASS_TEST)
    probs = (out.probs.float() if temperature is None
             else apply_temperature(torch.log_softmax(out.logits.float(), -1), temperature)).cpu().numpy()
    prior = None
    if prior_model is not None:
        with seeded(seed + PASS_PRIOR, device):
            prior = seeded_output(prior_model, b, "multilabel", seed + PASS_PRIOR).probs.float().cpu().numpy()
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
