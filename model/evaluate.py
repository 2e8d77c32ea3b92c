"""Evaluate a trained run on the test role: metrics, reliability diagram, BEV figures, latency.

`evaluate_run(run_dir)` reads the run's resolved config, loads the selected stage-2 model
(`stage2/best.pt`), streams the test role through `model.metrics.MetricSuite` (with every rule
of the artifacts for the violation rates; OOD = a sample from the city the model was *not*
trained on, when it was trained on one) and writes `eval/`:

- metrics.json: all metrics, the sample count, latency and throughput; with
  ``eval.calibrate="temperature"`` the NLL/ECE/entropy columns are those of the predictive
  distribution after post-hoc temperature scaling (``model.calibration``, T fitted on the
  validation role, recorded as ``posthoc_temperature``), and ``NLL_raw`` / ``ECE_raw`` keep
  the uncalibrated values;
- reliability.png: accuracy vs confidence of the top-1 anchor (15 bins);
- bev_<sample_idx>.png: raster, ground truth, top anchors of the prior (stage-1 rule
  compliance, when the run has a prior) and of the posterior, uncertainty shading.
"""

from __future__ import annotations

import json
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from model.api import Batch
from model.config import Config, config_from_dict
from model.metrics import MetricSuite
from model.runtime import DistInfo, atomic_write_json, resolve_device
from model.train import (
    Context,
    TrainingError,
    build_model,
    eval_loader,
    load_trained,
    open_artifacts,
    set_temperature,
)

__all__ = ["evaluate_run", "measure_latency", "measure_run_latency"]


def load_run_config(run_dir: Path) -> Config:
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise TrainingError(f"{run_dir} is not a run directory (no config.json); "
                            "pass the --out folder of `shift-train run`")
    return config_from_dict(json.loads(path.read_text()))


@torch.no_grad()
def measure_latency(model: nn.Module, batch: Batch, device: torch.device, repeats: int = 30,
                    warmup: int = 5) -> dict[str, float]:
    """Median wall time of one single-sample prediction (ms), and eval-batch throughput."""
    model.eval()
    one = Batch(**{k: v[:1] for k, v in batch.__dict__.items()}).to(device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    times = []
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


def _prior_model(cfg: Config, run_dir: Path, num_anchors: int, device: torch.device) -> nn.Module | None:
    meta = json.loads((run_dir / "run.json").read_text()) if (run_dir / "run.json").exists() else {}
    prior_path = meta.get("prior")
    if not prior_path or not (Path(prior_path) / "prior.json").exists():
        return None
    from model.priors import Prior, init_from_prior

    model = build_model(cfg, num_anchors)
    init_from_prior(model, Prior.load(prior_path), include_het=True)
    set_temperature(model, cfg.stage1.temperature)
    return model.to(device).eval()


@torch.no_grad()
def validation_log_probs(ctx: Context, model: nn.Module, cfg: Config) -> tuple[torch.Tensor, torch.Tensor]:
    """``(log p [N, K], gt_class [N])`` of the model's predictive distribution on the validation
    role (the training city, as in training), for post-hoc calibration."""
    from model.data import ArtifactDataset

    ds = ArtifactDataset(cfg.data.artifacts, "val", city=cfg.data.train_city or None, fraction=1.0,
                         seed=cfg.run.seed)
    if len(ds) == 0:
        raise TrainingError(f"eval.calibrate={cfg.eval.calibrate!r} needs validation samples, but the val "
                            f"role of {cfg.data.artifacts} is empty; use --set eval.calibrate=none")
    lps, ys = [], []
    for batch in eval_loader(ctx, ds):
        b = batch.to(ctx.device)
        lps.append(torch.log_softmax(model(b, task="multiclass").logits.float(), -1).cpu())
        ys.append(b.gt_class.cpu())
    return torch.cat(lps), torch.cat(ys)


def evaluate_run(run_dir: Path, *, role: str | None = None, n_qualitative: int | None = None,
                 device: str | None = None, artifacts: str | None = None) -> dict[str, Any]:
    """Evaluate the selected model of `run_dir`; returns (and writes) eval/metrics.json."""
    from model.data import ArtifactDataset
    from model.plots import bev_figure, choose_samples, reliability_diagram

    run_dir = Path(run_dir)
    cfg = load_run_config(run_dir)
    if artifacts:
        cfg.data.artifacts = artifacts
    if device:
        cfg.run.device = device
    role = role or cfg.eval.role
    n_q = cfg.eval.n_qualitative if n_qualitative is None else n_qualitative
    manifest = open_artifacts(cfg)
    dev = resolve_device(cfg.run.device)
    ctx = Context(cfg, dev, DistInfo(), None, False)
    rule_names = [r["id"] for r in manifest.get("rules", [])]
    ds = ArtifactDataset(cfg.data.artifacts, role, rules=rule_names or None, city=cfg.data.test_city or None,
                         fraction=1.0, seed=cfg.run.seed)
    if len(ds) == 0:
        raise TrainingError(f"the {role} role of {cfg.data.artifacts} has no samples"
                            + (f" in {cfg.data.test_city}" if cfg.data.test_city else ""))
    anchors = ds.anchors
    model = load_trained(cfg, run_dir, dev, anchors.shape[0])
    suite = MetricSuite(anchors, rule_names=rule_names)
    temperature = 1.0
    raw_suite = None
    if cfg.eval.calibrate == "temperature":
        from model.calibration import fit_temperature

        temperature = fit_temperature(*validation_log_probs(ctx, model, cfg))
        raw_suite = MetricSuite(anchors)
    out_dir = run_dir / "eval"
    picks = set(choose_samples(len(ds), n_q))
    kept: list[tuple[int, dict[str, Any]]] = []
    first_batch = None
    pos = 0
    with torch.no_grad():
        for batch in eval_loader(ctx, ds):
            first_batch = first_batch or batch
            b = batch.to(dev)
            out = model(b, task="multiclass")
            if raw_suite is not None:
                raw_suite.update(out.probs.float(), b.future, b.gt_class)
                probs = torch.softmax(torch.log_softmax(out.logits.float(), -1) / temperature, -1)
                out = type(out)(out.logits, probs, out.epistemic, out.aleatoric, out.details)
            if cfg.data.train_city:
                ood = b.city_is_boston != (cfg.data.train_city == "boston")
            else:
                ood = None
            suite.update(out.probs.float(), b.future, b.gt_class, rule_labels=b.rule_labels,
                         epistemic=out.epistemic.float(), aleatoric=out.aleatoric.float(), ood=ood)
            for j in range(len(b)):
                if pos + j in picks:
                    kept.append((pos + j, {
                        "image": (batch.image[j].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8),
                        "future": batch.future[j].numpy(), "probs": out.probs[j].float().cpu().numpy(),
                        "epistemic": float(out.epistemic[j]), "aleatoric": float(out.aleatoric[j]),
                        "sample_idx": int(batch.sample_idx[j]), "batch": Batch(
                            **{k: v[j:j + 1] for k, v in batch.__dict__.items()})}))
            pos += len(b)
    metrics = suite.compute()
    metrics["posthoc_temperature"] = temperature
    if raw_suite is not None:
        raw = raw_suite.compute()
        metrics["NLL_raw"], metrics["ECE_raw"] = raw["NLL"], raw["ECE"]
    metrics["n_samples"] = pos
    metrics.update(measure_latency(model, first_batch, dev))
    reliability_diagram(suite.ece.reliability(), out_dir / "reliability.png",
                        title=f"{cfg.model.name} ({role})", ece=metrics["ECE"])
    prior_model = _prior_model(cfg, run_dir, anchors.shape[0], dev) if kept else None
    max_epi = max((k["epistemic"] for _, k in kept), default=None)
    figures = []
    for _, item in kept:
        prior_probs = None
        if prior_model is not None:
            with torch.no_grad():
                prior_probs = prior_model(item["batch"].to(dev), task="multilabel").probs[0].float().cpu().numpy()
        path = out_dir / f"bev_{item['sample_idx']}.png"
        bev_figure(item["image"], manifest.get("raster", {}), anchors.numpy(), item["future"],
                   item["probs"], path, prior_probs=prior_probs, epistemic=item["epistemic"],
                   aleatoric=item["aleatoric"], top=cfg.eval.top_anchors,
                   title=f"{cfg.model.name} · sample {item['sample_idx']}", max_epistemic=max_epi)
        figures.append(path.name)
    metrics["figures"] = figures
    metrics["role"] = role
    atomic_write_json(out_dir / "metrics.json", metrics)
    return metrics
