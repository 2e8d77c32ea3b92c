"""`shift-train` through Typer's CliRunner: help, bad input (one line, exit 2), a real run."""

import json

import pytest
from typer.testing import CliRunner

from model.cli import app
from tests.fixtures.tiny_artifacts import write_tiny_artifacts

from .helpers import TINY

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
