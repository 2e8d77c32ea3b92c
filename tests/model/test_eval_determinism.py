"""Evaluation is a function of (checkpoint, data, config, seed): the same metrics from two
separate processes, other torch thread counts and other batch sizes; per-sample arrays whose
means are the metrics.

Tolerance: per-sample values agree to 1e-4 relative / 1e-5 absolute (float32 convolutions and
matrix products may sum in another order at another batch size or thread count; measured on a
cpu-small SHIFT model of the small world, 1 thread / batch 256 vs 2 threads / batch 37: NLL
<= 3e-6 relative, epistemic (the float32 GP variance) <= 3e-5); discrete values (top-1 anchor,
rank, correctness, rule violations of the top anchors) agree exactly.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from model.config import load_config
from model.evaluate import evaluate_run, read_per_sample
from model.train import run_full

from .training.helpers import TINY

ROOT = Path(__file__).resolve().parents[2]
EXACT = ("sample_idx", "gt_class", "top1", "RNK", "correct", "scene", "city", "ood")
RTOL, ATOL = 1e-4, 1e-5

SCRIPT = """
import sys, torch
torch.set_num_threads(int(sys.argv[3]))
from model.evaluate import evaluate_run
evaluate_run(sys.argv[1], out_dir=sys.argv[2], batch_size=int(sys.argv[4]), n_qualitative=0)
"""


@pytest.fixture(scope="module")
def trained(tiny_artifacts, tmp_path_factory):
    """A tiny SHIFT run (HetSNGP head: the only one with MC noise at evaluation) and an SNGP
    run, both with the post-hoc temperature (its validation pass draws noise too)."""
    runs = {}
    for model in ("shift", "sngp"):
        run = tmp_path_factory.mktemp(f"det-{model}")
        cfg = load_config("cpu-small", [*TINY, f"data.artifacts={tiny_artifacts}", f"model.name={model}",
                                        "stage2.epochs=1", "eval.n_qualitative=0", "eval.calibrate=temperature"])
        run_full(cfg, run)
        runs[model] = run
    return runs


def _subprocess_eval(run: Path, out: Path, threads: int, batch: int) -> tuple[dict, dict]:
    subprocess.run([sys.executable, "-c", SCRIPT, str(run), str(out), str(threads), str(batch)],
                   cwd=ROOT, check=True, timeout=300)
    return json.loads((out / "metrics.json").read_text()), read_per_sample(out / "per_sample.parquet")


def _assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if key in EXACT or key.startswith("viol_top") or key.startswith("active/") or a[key].dtype.kind in "OUSb":
            assert np.array_equal(a[key], b[key]), key
        else:
            np.testing.assert_allclose(a[key], b[key], rtol=RTOL, atol=ATOL, err_msg=key)


def _metric_values(m: dict) -> dict:
    skip = ("latency", "throughput", "figures")
    return {k: v for k, v in m.items() if isinstance(v, float) and not any(s in k for s in skip)}


@pytest.mark.parametrize("model", ["shift", "sngp"])
def test_same_metrics_across_processes_threads_and_batch_sizes(trained, tmp_path, model):
    run = trained[model]
    m1, c1 = _subprocess_eval(run, tmp_path / "p1", threads=1, batch=16)
    m2, c2 = _subprocess_eval(run, tmp_path / "p2", threads=2, batch=5)
    m3 = evaluate_run(run, out_dir=tmp_path / "here", batch_size=3, n_qualitative=0)
    c3 = read_per_sample(tmp_path / "here" / "per_sample.parquet")
    _assert_same(c1, c2)
    _assert_same(c1, c3)
    v1, v2, v3 = (_metric_values(m) for m in (m1, m2, m3))
    assert v1.keys() == v2.keys() == v3.keys()
    for key in v1:
        assert v2[key] == pytest.approx(v1[key], rel=RTOL, abs=ATOL, nan_ok=True), key
        assert v3[key] == pytest.approx(v1[key], rel=RTOL, abs=ATOL, nan_ok=True), key
    assert m1["eval_seed"] == m2["eval_seed"] == m3["eval_seed"] == 0


def test_the_evaluation_seed_is_recorded_and_used(trained, tmp_path):
    run = trained["shift"]
    a = evaluate_run(run, out_dir=tmp_path / "s0", n_qualitative=0)
    b = evaluate_run(run, out_dir=tmp_path / "s0b", n_qualitative=0)
    c = evaluate_run(run, out_dir=tmp_path / "s7", n_qualitative=0, seed=7)
    assert a["eval_seed"] == 0 and c["eval_seed"] == 7
    assert a["NLL"] == b["NLL"]  # same seed, same process: bit-identical
    pa, pc = (read_per_sample(tmp_path / d / "per_sample.parquet") for d in ("s0", "s7"))
    assert not np.array_equal(pa["NLL_raw"], pc["NLL_raw"])  # the MC noise follows the seed


def test_per_sample_means_are_the_metrics(trained):
    """eval/per_sample.parquet holds one row per test sample; its column means (and the ECE of
    its confidence/correctness) reproduce metrics.json, which MetricSuite computed."""
    from model.experiments import Row, row_metrics

    for model, run in trained.items():
        m = json.loads((run / "eval" / "metrics.json").read_text()) if (run / "eval" / "metrics.json").exists() \
            else evaluate_run(run, n_qualitative=0)
        cols = read_per_sample(run)
        assert len(cols["sample_idx"]) == m["n_samples"] and np.all(np.diff(cols["sample_idx"]) > 0)
        derived = row_metrics(Row("", model, model), m, cols)
        for key in ("minADE_1", "minADE_5", "minFDE_1", "minFDE_5", "MissRate_5@2m", "NLL", "NLL_raw", "RNK",
                    "ECE", "ECE_raw", "viol_top1/all", "viol_top5/all", "viol_mass/all",
                    "viol_top1/drivable_area", "viol_mass/red_light", "active/right_of_way"):
            assert derived[key] == pytest.approx(m[key], rel=1e-9, abs=1e-12), (model, key)
        for kind in ("viol_top1", "viol_top5", "viol_mass"):  # restricted to samples where the rule is active
            act = cols["active/red_light"] > 0
            want = cols[f"{kind}/red_light"][act].mean() if act.any() else np.nan
            assert derived[f"active_{kind}/red_light"] == pytest.approx(want, nan_ok=True)
        assert set(m["by_city"]) == set(cols["city"])


def test_prior_quality_is_reported_for_runs_with_a_prior(trained):
    m = json.loads((trained["shift"] / "eval" / "metrics.json").read_text())
    q = m["prior_quality"]
    for rule in ("drivable_area", "red_light", "right_of_way", "pedestrian_crossing", "all"):
        assert 0.0 <= q[f"brier/{rule}"] <= 1.0
        assert 0.0 <= q[f"active/{rule}"] <= 1.0
    assert "prior_quality" not in json.loads((trained["sngp"] / "eval" / "metrics.json").read_text())


def test_prior_scores_by_hand():
    from model.evaluate import prior_scores

    # 2 samples x 4 anchors, one rule. Sample 0: anchors 0, 1 comply; sample 1: all comply (inactive).
    labels = np.array([[[True, True, False, False]], [[True, True, True, True]]])
    q = np.array([[0.9, 0.6, 0.7, 0.1], [0.5, 0.5, 0.5, 0.5]])
    s = prior_scores(q, labels, ["r"])
    assert s["active/r"] == 0.5
    # Brier over all 8 anchors: (0.01 + 0.16 + 0.49 + 0.01 + 4 * 0.25) / 8
    assert s["brier/r"] == pytest.approx((0.01 + 0.16 + 0.49 + 0.01 + 1.0) / 8)
    # sample 0 only: compliant scores {0.9, 0.6} vs violating {0.7, 0.1}: 3 of 4 pairs ordered
    assert s["auroc/r"] == pytest.approx(0.75) and s["auroc_within/r"] == pytest.approx(0.75)
    assert s["auroc/all"] == pytest.approx(0.75)
