"""Experiment tables with paired statistics: synthetic per-sample data with known differences,
the geo protocol (one trained model per training city, ID and OoD rows), `experiment all`."""

import json
import math

import numpy as np
import pytest

from model.experiments import (
    EXPERIMENTS,
    PROTOCOLS,
    Protocol,
    Row,
    format_table,
    paired_stats,
    run_all,
    run_experiment,
    write_index,
)

from .training.helpers import TINY

FAST = [*TINY, "stage2.epochs=1", "eval.n_qualitative=0"]


def _columns(x: np.ndarray, scenes: np.ndarray) -> dict[str, np.ndarray]:
    n = len(x)
    return {"sample_idx": np.arange(n), "scene": scenes, "city": np.array(["boston"] * n, dtype=object),
            "minADE_1": x, "conf": np.full(n, 0.5), "correct": (np.arange(n) % 2).astype(float)}


def test_paired_stats_resolve_a_known_difference():
    """B is 0.1 m better than the reference on every sample of every seed (resolved by both
    intervals); C differs by +-1 alternating (mean 0: resolved by neither)."""
    proto = Protocol("t", "T", (Row("", "Ref", "sngp"), Row("", "B", "shift"), Row("", "C", "covernet")))
    rng = np.random.default_rng(0)
    scenes = np.repeat(np.arange(20), 10).astype(str)
    base = [rng.gamma(2.0, 1.5, 200) + s for s in range(3)]  # seeds shift everything
    alt = np.where(np.arange(200) % 2 == 0, 1.0, -1.0)
    columns = {"ref": [_columns(b, scenes) for b in base],
               "b": [_columns(b - 0.1, scenes) for b in base],
               "c": [_columns(b + alt, scenes) for b in base]}
    results = {k: [{"minADE_1": float(c["minADE_1"].mean()), "ECE": 0.0} for c in v] for k, v in columns.items()}
    stats = paired_stats(proto, results, columns, reps=500)
    assert set(stats) == {"b", "c"}
    b, c = stats["b"]["minADE_1"], stats["c"]["minADE_1"]
    assert b["seeds"]["estimate"] == pytest.approx(-0.1) and b["resolved"]
    assert b["bootstrap_scenes"]["low"] == pytest.approx(-0.1) and b["bootstrap_scenes"]["high"] == pytest.approx(-0.1)
    assert c["seeds"]["estimate"] == pytest.approx(0.0, abs=1e-12) and not c["resolved"]
    assert c["bootstrap_scenes"]["low"] < 0 < c["bootstrap_scenes"]["high"]
    ref_mean = np.mean([x.mean() for x in base])
    assert c["detectable_relative"] == pytest.approx(
        max(c["seeds"]["half_width"], c["bootstrap_scenes"]["half_width"]) / ref_mean)
    text = format_table(proto, results, [0, 1, 2], stats, reps=500)
    row_b = next(ln for ln in text.splitlines() if ln.startswith("| B |") and "[" in ln)
    assert row_b.split(" | ")[1].startswith("−0.10 [−0.10, −0.10] [−0.10, −0.10] ✓")
    row_c = next(ln for ln in text.splitlines() if ln.startswith("| C |") and "[" in ln)
    assert "✓" not in row_c.split(" | ")[1]


def test_geo_evaluates_each_trained_model_on_both_cities(tiny_artifacts, tmp_path):
    table = run_experiment("geo", str(tiny_artifacts), out=tmp_path, seeds=[0], overrides=FAST, log=lambda s: None)
    runs = sorted(p.name for p in (tmp_path / "geo" / "runs").iterdir())
    assert len(runs) == 6 and all(r.startswith("train-") for r in runs)  # 12 table rows, 6 trained models
    res = json.loads((tmp_path / "geo" / "results.json").read_text())
    by_slug = {r["slug"]: r for r in res["rows"]}
    per_sample = json.loads((tmp_path / "geo" / "runs" / runs[0] / "seed0" / "eval" / "metrics.json").read_text())
    n_city = {c: v["n_samples"] for c, v in per_sample["by_city"].items()}
    for r in PROTOCOLS["geo"].rows:
        m = by_slug[r.slug]["per_seed"][0]
        assert m["n_samples"] == n_city[r.test_city]
        train = r.overrides[0].split("=")[1]
        if train == r.test_city:
            assert "auroc_epistemic" not in m
        else:
            assert 0.0 <= m["auroc_aleatoric"] <= 1.0  # both cities in the evaluated test role
    # ID and OoD rows of one trained model: different test samples, same model
    bb = by_slug["boston-boston-id-sngp-u-without-rules"]["per_seed"][0]
    bs = by_slug["boston-singapore-ood-sngp-u-without-rules"]["per_seed"][0]
    assert bb["minADE_1"] != bs["minADE_1"] and bb["posthoc_temperature"] == bs["posthoc_temperature"]
    text = table.read_text()
    # main, diff, 2 rule tables, calibration breakdown
    assert "AUROC epi" in text and text.count("| Boston → Singapore (OoD) |") == 5
    # the breakdown of a row is that of its test samples: one city only, the row's
    calib = bs["calibration"]["raw"]["strata"]
    assert calib["all"]["n"] == bs["n_samples"] and bs["calibration"]["partitions"]["city"] == ["singapore"]
    assert calib["all"]["ECE"] == pytest.approx(bs["ECE_raw"], rel=1e-12)
    summary = json.loads((tmp_path / "geo" / "stats.json").read_text())["calibration"]
    assert summary["boston-singapore-ood-sngp-u-without-rules"]["all"]["n"] == bs["n_samples"]


def test_experiment_all_writes_every_table_and_copies_shared_runs(tiny_artifacts, tmp_path):
    logs: list[str] = []
    index = run_all(str(tiny_artifacts), out=tmp_path, names=("full", "ablation"), seeds=[0, 1],
                    overrides=FAST, log=logs.append, reps=200)
    text = index.read_text()
    assert "[Table I: full training data](full/table.md) | 2 (0, 1) |" in text and "| all |" in text
    # a table re-run alone with other seeds is indexed as it was run, beside the others
    run_experiment("full", str(tiny_artifacts), out=tmp_path, seeds=[0, 1, 2], overrides=FAST, log=logs.append,
                   reps=200)
    text = write_index(tmp_path).read_text()
    assert "(full/table.md) | 3 (0, 1, 2) |" in text and "(ablation/table.md) | 2 (0, 1) |" in text
    for name in ("full", "ablation"):
        assert (tmp_path / name / "table.md").exists() and (tmp_path / name / "paired_differences.png").exists()
    # SNGP_U and SHIFT unified of the ablation are the runs of `full`: copied, not trained again
    copied = [ln for ln in logs if "copied" in ln]
    assert len(copied) == 4, copied
    a = json.loads((tmp_path / "ablation" / "runs" / "shift-unified-prior" / "seed1" / "eval" / "metrics.json").read_text())
    f = json.loads((tmp_path / "full" / "runs" / "shift-unified-prior" / "seed1" / "eval" / "metrics.json").read_text())
    assert a["minADE_1"] == f["minADE_1"]
    stats = json.loads((tmp_path / "ablation" / "stats.json").read_text())
    e = stats["rows"]["shift-unified-prior"]["minADE_1"]
    assert e["seeds"]["n"] == 2 and not math.isnan(e["seeds"]["low"])
    assert EXPERIMENTS == ("full", "reduced", "geo", "ablation")


def test_cli_evaluate_takes_a_seed_and_a_batch_size(tiny_artifacts, tmp_path):
    from typer.testing import CliRunner

    from model.cli import app

    runner = CliRunner()
    res = runner.invoke(app, ["run", "-a", str(tiny_artifacts), "-o", str(tmp_path / "r"), "-m", "shift",
                              "--no-evaluate", "-q", *sum((["--set", s] for s in FAST), [])])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["evaluate", str(tmp_path / "r"), "--figures", "0", "--seed", "3", "--batch-size", "4"])
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "r" / "eval" / "metrics.json").read_text())
    assert m["eval_seed"] == 3 and (tmp_path / "r" / "eval" / "per_sample.parquet").exists()
    res = runner.invoke(app, ["experiment", "all", "-a", str(tiny_artifacts), "-o", str(tmp_path / "x"),
                              "--rows", "covernet"])
    assert res.exit_code == 2 and "--rows" in res.output
