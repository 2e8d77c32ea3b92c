"""`shift-train` through Typer's CliRunner: help, bad input (one line, exit 2), a real run."""

import json

import pytest
from typer.testing import CliRunner

from model.cli import app
from tests.fixtures.tiny_artifacts import write_tiny_artifacts
from tests.model.training.helpers import TINY

runner = CliRunner()
SETS = [x for s in TINY for x in ("--set", s)]


@pytest.mark.parametrize("cmd", ["stage1", "stage2", "run", "evaluate", "experiment"])
def test_help_explains_each_command(cmd):
    res = runner.invoke(app, [cmd, "--help"])
    assert res.exit_code == 0
    assert "Usage" in res.output


def _one_line_error(res, *needles):
    assert res.exit_code == 2, res.output
    msg = res.output.strip()
    assert msg.startswith("error:") and "Traceback" not in msg
    for n in needles:
        assert n in msg, msg


def test_missing_artifact_dir(tmp_path):
    res = runner.invoke(app, ["run", "-a", str(tmp_path / "nope"), "-o", str(tmp_path / "r"), *SETS])
    _one_line_error(res, "does not exist", "shift-label build")


def test_schema_mismatch(tmp_path):
    art = write_tiny_artifacts(tmp_path / "ds-v2", n=20, schema_version=2)
    res = runner.invoke(app, ["stage1", "-a", str(art), "-o", str(tmp_path / "r"), *SETS])
    _one_line_error(res, "schema_version 2", "version 1")


def test_unknown_model_and_preset(tiny_artifacts, tmp_path):
    res = runner.invoke(app, ["run", "-a", str(tiny_artifacts), "-o", str(tmp_path / "r"), "-m", "gpt"])
    _one_line_error(res, "unknown model 'gpt'", "shift-norules")
    res = runner.invoke(app, ["run", "-a", str(tiny_artifacts), "-o", str(tmp_path / "r"), "-p", "huge"])
    _one_line_error(res, "unknown preset 'huge'")
    res = runner.invoke(app, ["run", "-a", str(tiny_artifacts), "-o", str(tmp_path / "r"), "--set", "stage2.lr=fast"])
    _one_line_error(res, "stage2.lr: expected float")


def test_stage1_then_stage2_then_evaluate(tiny_artifacts, tmp_path):
    res = runner.invoke(app, ["stage1", "-a", str(tiny_artifacts), "-o", str(tmp_path / "s1"),
                              "-m", "shift", "--mode", "unified", *SETS])
    assert res.exit_code == 0, res.output
    prior = tmp_path / "s1" / "prior"
    assert (prior / "prior.json").exists()
    res = runner.invoke(app, ["stage2", "-a", str(tiny_artifacts), "-o", str(tmp_path / "s2"),
                              "-m", "shift", "--prior", str(prior), *SETS])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["evaluate", str(tmp_path / "s2"), "--figures", "0"])
    assert res.exit_code == 0, res.output
    metrics = json.loads((tmp_path / "s2" / "eval" / "metrics.json").read_text())
    assert metrics["n_samples"] == 9 and metrics["figures"] == []
    res = runner.invoke(app, ["evaluate", str(tmp_path / "nothing")])
    _one_line_error(res, "not a run directory")


def test_stage2_with_a_broken_prior(tiny_artifacts, tmp_path):
    bad = tmp_path / "prior"
    bad.mkdir()
    (bad / "prior.json").write_text("{")
    (bad / "prior.pt").write_bytes(b"x")
    res = runner.invoke(app, ["stage2", "-a", str(tiny_artifacts), "-o", str(tmp_path / "s2"),
                              "-m", "shift", "--prior", str(bad), *SETS])
    _one_line_error(res, "not valid JSON")


@pytest.mark.parametrize("args, needle", [
    (["run", "--seed", "-1"], "--seed must be >= 0, got -1"),
    (["run", "--set", "stage2.epochs=-3"], "stage2.epochs must be >= 1"),
    (["run", "--set", "stage1.epochs=0"], "stage1.epochs must be >= 1"),
    (["run", "--set", "data.batch_size=0"], "data.batch_size must be >= 1, got 0"),
    (["run", "--set", "stage1.batch_size=-1"], "stage1.batch_size must be >= 0"),
    (["run", "--set", "stage1.lr=0"], "stage1.lr must be > 0"),
    (["run", "--set", "stage2.lr=-0.1"], "stage2.lr must be >= 0"),
    (["run", "--set", "stage2.lr=nan"], "stage2.lr must be >= 0"),
    (["run", "--set", "stage2.momentum=1.5"], "stage2.momentum must be in [0, 1)"),
    (["run", "--set", "stage1.patience=0"], "stage1.patience must be >= 1"),
    (["run", "--set", "data.fraction=0"], "data.fraction must be in (0, 1]"),
    (["run", "--set", "data.num_workers=-1"], "data.num_workers must be >= 0"),
    (["run", "--set", "model.rff_dim=0"], "model.rff_dim must be >= 1"),
    (["run", "--set", "stage2.temperature=0"], "stage2.temperature must be > 0"),
    (["run", "--set", "stage2.lr_by_fraction={\"0.5\"=-1.0}"], "stage2.lr_by_fraction.0.5 must be > 0"),
    (["stage1", "--seed", "-5"], "--seed must be >= 0"),
    (["evaluate", "RUN", "--figures", "-1"], "--figures must be >= 0, got -1"),
    (["experiment", "full", "--jobs", "0"], "--jobs must be >= 1, got 0"),
    (["experiment", "full", "--seeds", "0"], "a count of seeds must be >= 1"),
    (["experiment", "full", "--seeds", "-1,2"], "seeds must be >= 0"),
    (["experiment", "full", "--seeds", "1,1"], "a seed is repeated"),
    (["experiment", "full", "--seeds", ","], "no seed given"),
    (["experiment", "full", "--seeds", "x"], "expected a count"),
    (["experiment", "full", "--set", "eval.n_qualitative=-1"], "eval.n_qualitative must be >= 0"),
    (["experiment", "full", "--eval-seed", "-1"], "--eval-seed must be >= 0"),
    (["evaluate", "RUN", "--seed", "-1"], "--seed must be >= 0"),
    (["evaluate", "RUN", "--batch-size", "0"], "--batch-size must be >= 1, got 0"),
])
def test_numeric_flags_are_validated(tiny_artifacts, tmp_path, args, needle):
    cmd, *rest = args
    if cmd == "evaluate":
        full = ["evaluate", str(tmp_path), *rest[1:]]
    elif cmd == "experiment":
        full = ["experiment", rest[0], "-a", str(tiny_artifacts), "-o", str(tmp_path / "x"), *rest[1:]]
    else:
        full = [cmd, "-a", str(tiny_artifacts), "-o", str(tmp_path / "r"), *rest]
    res = runner.invoke(app, full)
    _one_line_error(res, needle)
    assert len(res.output.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists() and not (tmp_path / "x").exists()
