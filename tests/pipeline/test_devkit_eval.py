"""`shift-train export --format nuscenes` and `shift-label devkit-eval`: a run's test predictions,
scored by the devkit's own `compute_metrics` (challenge config, OffRoadRate included), agree
with the project's metrics where both define the same quantity."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from model.cli import app as train_app
from model.evaluate import evaluate_run
from pipeline.cli.label import app as label_app
from tests.model.training.helpers import train_tiny_shift

# ours (metrics.json) -> the devkit's (flattened name@k); ADE/FDE in metres, miss rate a share
SAME = {"minADE_1": "MinADEK@1", "minADE_5": "MinADEK@5", "minFDE_1": "MinFDEK@1", "minFDE_5": "MinFDEK@5",
        "MissRate_1@2m": "MissRateTopK_2@1", "MissRate_5@2m": "MissRateTopK_2@5"}


@pytest.fixture(scope="module")
def exported(mini_artifacts, tmp_path_factory):
    run = tmp_path_factory.mktemp("devkit-run")
    train_tiny_shift(mini_artifacts, run)
    metrics = evaluate_run(run, n_qualitative=0)
    res = CliRunner().invoke(train_app, ["export", str(run), "--top-k", "10", "--quiet"])
    assert res.exit_code == 0, res.output
    path = res.stdout.strip()
    return run, metrics, path


def test_export_is_the_devkits_format_in_the_global_frame(exported):
    from nuscenes.eval.prediction.data_classes import Prediction

    run, metrics, path = exported
    records = json.loads(Path(path).read_text())
    assert len(records) == metrics["n_samples"]
    for r in records[:20]:
        p = Prediction.deserialize(r)
        assert p.prediction.shape == (10, 12, 2)
        assert abs(p.probabilities.sum()) <= 1.0 + 1e-6 and (p.probabilities[:-1] >= p.probabilities[1:]).all()
    # the global frame: the synthetic maps' content lies in [60, 340] m, not around the origin
    xs = [pt[0] for r in records[:20] for pt in r["prediction"][0]]
    assert 40 < sum(xs) / len(xs) < 360


def test_devkit_metrics_agree_with_ours(exported, mini_world, tmp_path):
    run, metrics, path = exported
    out = tmp_path / "devkit.json"
    res = CliRunner().invoke(label_app, ["devkit-eval", "--predictions", path, "--dataroot", str(mini_world),
                                         "--version", "v1.0-mini", "--json", "--out", str(out)])
    assert res.exit_code == 0, res.output
    dk = json.loads(res.stdout)
    assert json.loads(out.read_text())["metrics"] == dk
    for ours, theirs in SAME.items():
        assert dk[theirs] == pytest.approx(metrics[ours], abs=1e-4), (ours, theirs)
    assert 0.0 <= dk["OffRoadRate"] <= 1.0 and "MinADEK@10" in dk


def test_bad_predictions_are_one_line(mini_world, tmp_path):
    bad = tmp_path / "bad.json"
    for content, want in (("{not json", "not readable JSON"), ("[]", "non-empty JSON list"),
                          ('[{"instance": "a", "sample": "b", "prediction": [[1, 2]], "probabilities": [1]}]',
                           "not a devkit prediction"),
                          ('[{"instance": "a", "sample": "b", "prediction": [[[1, 2]]], "probabilities": [1]}]',
                           "not annotations of")):
        bad.write_text(content)
        res = CliRunner().invoke(label_app, ["devkit-eval", "--predictions", str(bad), "--dataroot", str(mini_world),
                                             "--version", "v1.0-mini", "--no-offroad"])
        assert res.exit_code == 2, res.output
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("error:") and want in lines[0], res.stderr


def test_records_the_devkit_would_misread_are_refused(exported, mini_world, tmp_path):
    """Shapes other than [modes, 12, 2], NaN, and a repeated record: the devkit would broadcast,
    sort NaN arbitrarily or count the sample twice."""
    _, _, path = exported
    good = json.loads(Path(path).read_text())
    r0 = good[0]
    cases = {
        "of shape [12, 1]": [{**r0, "prediction": [[[x[0]] for x in m] for m in r0["prediction"]]}],
        "of shape [6, 2]": [{**r0, "prediction": [m[:6] for m in r0["prediction"]]}],
        "non-finite": [{**r0, "probabilities": [float("nan")] * len(r0["probabilities"])}],
        "repeats": [r0, r0],
    }
    for want, records in cases.items():
        f = tmp_path / "p.json"
        f.write_text(json.dumps(records).replace("NaN", "NaN"))
        res = CliRunner().invoke(label_app, ["devkit-eval", "--predictions", str(f), "--dataroot", str(mini_world),
                                             "--version", "v1.0-mini", "--no-offroad"])
        assert res.exit_code == 2, (want, res.output)
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and want in lines[0], (want, res.stderr)


def test_export_refuses_too_many_modes_in_one_line(exported):
    run, _, _ = exported
    res = CliRunner().invoke(train_app, ["export", str(run), "--top-k", "26", "--quiet"])
    assert res.exit_code == 2 and "--top-k must be in 1..25" in res.stderr and "Traceback" not in res.output
