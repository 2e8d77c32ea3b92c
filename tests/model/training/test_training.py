"""Two-stage training on a tiny artifact set: outputs, GP precision bookkeeping, resume."""

import json

import pytest
import torch

from model.config import load_config
from model.evaluate import evaluate_run
from model.priors import Prior
from model.train import StopTraining, TrainingError, load_trained, run_full, run_stage2

from .helpers import TINY


def cfg_for(artifacts, *extra):
    return load_config("cpu-small", [*TINY, f"data.artifacts={artifacts}", *extra])


def test_two_stage_chained_run_writes_a_complete_run_dir(tiny_artifacts, tmp_path):
    cfg = cfg_for(tiny_artifacts, "model.name=shift", "stage1.mode=chained")
    res, prior_dir = run_full(cfg, tmp_path / "run")
    run = tmp_path / "run"
    meta = json.loads((run / "run.json").read_text())
    manifest = json.loads((tiny_artifacts / "manifest.json").read_text())
    assert meta["artifacts"]["dataset_id"] == manifest["dataset_id"]
    assert len(meta["artifacts"]["manifest_sha256"]) == 64
    assert meta["seed"] == 0 and "torch" in meta["versions"]
    assert json.loads((run / "config.json").read_text())["model"]["name"] == "shift"
    # chained prior: one stage-1 task per rule set, in order, each with its own history
    prior = Prior.load(prior_dir)
    assert prior.tasks == ["chained0-drivability", "chained1-stop"]
    assert (run / "stage1" / "task1-chained1-stop" / "metrics.csv").exists()
    rows = (run / "stage2" / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 and rows[0].startswith("epoch,train_loss")
    assert res.best_epoch in (0, 1) and res.best_value == pytest.approx(
        min(r["val_NLL"] for r in res.history))

    # the posterior precision = γ Σ̃⁻¹ + one epoch of Σ w φφᵀ (reset at every epoch start)
    model = load_trained(cfg, run, torch.device("cpu"), num_anchors=6)
    gp = model.head.gp
    assert torch.allclose(gp.prior_precision, cfg.stage2.gamma_gp * prior.precision)
    n_epoch = (len(res.history) and 28 // 8 * 8)  # 28 train samples, batch 8, drop_last
    assert int(gp.n_accumulated) == n_epoch
    increment = gp.precision - gp.prior_precision
    assert torch.linalg.eigvalsh(increment).min() > -1e-5  # a sum of outer products: PSD
    # init from the prior: RFF shared
    assert torch.equal(gp.rff_weight, prior.rff_weight)

    metrics = evaluate_run(run)
    assert {"minADE_1", "minADE_5", "minFDE_1", "NLL", "ECE", "RNK", "viol_top1/all",
            "viol_mass/drivable_area", "epistemic", "aleatoric", "latency_ms_per_sample"} <= set(metrics)
    assert metrics["n_samples"] == 9
    assert (run / "eval" / "reliability.png").stat().st_size > 1000
    assert len(list((run / "eval").glob("bev_*.png"))) == 1


def _state(run_dir):
    last = torch.load(run_dir / "stage2" / "last.pt", weights_only=False)
    hist = [{k: v for k, v in row.items() if k != "time_s"} for row in last["history"]]
    return last["model"], last["optimizer"]["state"], hist


def test_resume_after_a_kill_is_bit_identical(tiny_artifacts, tmp_path):
    cfg = cfg_for(tiny_artifacts, "model.name=shift", "stage1.mode=chained", "stage1.epochs=2",
                  "stage2.epochs=3")
    run_full(cfg, tmp_path / "straight")
    # killed after the first epoch of the first stage-1 task, then after stage-2 epoch 2
    with pytest.raises(StopTraining):
        run_full(cfg, tmp_path / "killed", stop_at=lambda d, e: d.name.startswith("task0") and e == 0)
    with pytest.raises(StopTraining):
        run_full(cfg, tmp_path / "killed", resume=True, stop_at=lambda d, e: d.name == "stage2" and e == 1)
    res, _ = run_full(cfg, tmp_path / "killed", resume=True)
    assert res.resumed_from == 2
    a_model, a_opt, a_hist = _state(tmp_path / "straight")
    b_model, b_opt, b_hist = _state(tmp_path / "killed")
    assert a_model.keys() == b_model.keys()
    for k in a_model:
        assert torch.equal(a_model[k], b_model[k]), k
    for k in a_opt:
        assert torch.equal(a_opt[k]["momentum_buffer"], b_opt[k]["momentum_buffer"])
    assert json.dumps(a_hist) == json.dumps(b_hist)  # NaN-safe, every float bit-equal


def test_stage2_of_a_rule_model_needs_a_prior(tiny_artifacts, tmp_path):
    with pytest.raises(TrainingError, match="needs a stage-1 prior"):
        run_stage2(cfg_for(tiny_artifacts, "model.name=sngp-rules"), tmp_path / "r")


def test_from_scratch_keeps_the_prior_features_only(tiny_artifacts, tmp_path):
    cfg = cfg_for(tiny_artifacts, "model.name=sngp-rules", "stage2.init_from_prior=false",
                  "stage2.epochs=1")
    res, prior_dir = run_full(cfg, tmp_path / "r")
    prior = Prior.load(prior_dir)
    model = load_trained(cfg, tmp_path / "r", torch.device("cpu"), num_anchors=6)
    assert torch.equal(model.head.gp.rff_weight, prior.rff_weight)
    # a random init trained one epoch is still far from the prior's extractor
    w = model.feature_extractor.hidden.weight
    assert not torch.allclose(w, prior.feature_extractor["hidden.weight"], atol=1e-3)


def test_the_trained_model_is_evaluated_with_the_stage2_temperature(tiny_artifacts, tmp_path):
    cfg = cfg_for(tiny_artifacts, "model.name=shift-norules", "stage2.epochs=1", "stage2.temperature=1.7")
    run_full(cfg, tmp_path / "r")
    assert load_trained(cfg, tmp_path / "r", torch.device("cpu"), num_anchors=6).head.temperature == 1.7


def test_posthoc_temperature_is_fitted_on_validation_and_keeps_rankings(tiny_artifacts, tmp_path):
    from model.calibration import fit_temperature
    from model.evaluate import validation_log_probs
    from model.runtime import DistInfo
    from model.train import Context

    cfg = cfg_for(tiny_artifacts, "model.name=sngp", "eval.calibrate=temperature", "eval.n_qualitative=0")
    run = tmp_path / "run"
    run_full(cfg, run)
    cal = evaluate_run(run)
    model = load_trained(cfg, run, torch.device("cpu"), num_anchors=6)
    ctx = Context(cfg, torch.device("cpu"), DistInfo(), None, False)
    assert cal["posthoc_temperature"] == pytest.approx(fit_temperature(*validation_log_probs(ctx, model, cfg)))
    # the same run evaluated without calibration: same rankings, its NLL/ECE are the raw ones
    conf = json.loads((run / "config.json").read_text())
    conf["eval"]["calibrate"] = "none"
    (run / "config.json").write_text(json.dumps(conf))
    raw = evaluate_run(run)
    assert raw["posthoc_temperature"] == 1.0 and "NLL_raw" not in raw
    for key in ("minADE_1", "minADE_5", "minFDE_1", "RNK", "viol_top1/all"):
        assert cal[key] == pytest.approx(raw[key])
    assert cal["NLL_raw"] == pytest.approx(raw["NLL"]) and cal["ECE_raw"] == pytest.approx(raw["ECE"])


def test_resume_refuses_a_run_of_another_configuration(tiny_artifacts, tmp_path):
    """--resume continues the same run only: a changed setting is one clear error naming it,
    while the artifacts' location and the progress display are not part of a run's identity."""
    import shutil

    cfg = cfg_for(tiny_artifacts, "model.name=covernet")
    run_full(cfg, tmp_path / "run")
    best = tmp_path / "run" / "stage2" / "best.pt"
    before = best.stat().st_mtime_ns
    changed = cfg_for(tiny_artifacts, "model.name=covernet", "stage2.lr=0.05")
    with pytest.raises(TrainingError, match=r"another configuration \(stage2\.lr: 0\.0 -> 0\.05\).*another --out, or delete"):
        run_full(changed, tmp_path / "run", resume=True)
    moved = tmp_path / "elsewhere" / tiny_artifacts.name
    shutil.copytree(tiny_artifacts, moved)
    res, _ = run_full(cfg_for(moved, "model.name=covernet", "run.progress=true"), tmp_path / "run", resume=True)
    assert best.stat().st_mtime_ns == before  # the finished run was reused, not retrained
    assert res.resumed_from == cfg.stage2.epochs
