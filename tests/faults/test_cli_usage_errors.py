"""A flag value of the wrong type, an unknown option or command, a missing option: one line on
stderr naming the flag and where the options are listed, exit 2, in all three CLIs (click's
usage box would be about six lines; pipeline/cli/README.md's convention is one line)."""

from __future__ import annotations

import subprocess
import sys

import pytest
from typer.testing import CliRunner

from model.cli import app as train_app
from pipeline.cli.label import app as label_app
from pipeline.cli.rules import app as rules_app

CASES = [
    (label_app, ["world", "--workers", "-2"], "--workers"),
    (label_app, ["world", "--seed", "-1", "--out", "x"], "--seed"),
    (label_app, ["build", "--limit", "abc"], "--limit"),
    (label_app, ["build", "--no-such-flag"], "--no-such-flag"),
    (label_app, ["stats"], "--artifacts"),
    (label_app, ["bogus"], "bogus"),
    (rules_app, ["generate", "a rule", "--seed", "-3"], "--seed"),
    (rules_app, ["generate", "a rule", "--timeout", "inf"], "--timeout"),  # was an OverflowError in a wait
    (label_app, ["build", "--chunk-size", "99999999999999999999999"], "--chunk-size"),
    (label_app, ["world", "--seed", str(2**32)], "--seed"),
    (rules_app, ["index", "--k", "zero"], "--k"),
    (rules_app, ["review", "--nope"], "--nope"),
    (train_app, ["experiment", "full", "--jobs", "abc"], "--jobs"),
    (train_app, ["run", "--bogus"], "--bogus"),
    (train_app, ["evaluate"], "run_dir"),
]


@pytest.mark.parametrize(("app", "args", "flag"), CASES, ids=[" ".join(c[1]) for c in CASES])
def test_a_usage_error_is_one_line_and_exit_2(app, args, flag):
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("error: ") and flag in lines[0] and "--help` lists the options" in lines[0]
    assert "Traceback" not in res.output and "╭" not in res.output


def test_the_console_script_path_is_one_line_too(tmp_path):
    """Not only under CliRunner: what `shift-label world --workers -2` runs, in a process."""
    out = subprocess.run([sys.executable, "-c", "import sys; from pipeline.cli.label import app; sys.exit(app())",
                          "world", "--workers", "-2", "--out", str(tmp_path / "w")],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr
    assert out.stderr.count("\n") == 1 and out.stderr.startswith("error: Invalid value for '--workers'")
    assert not (tmp_path / "w").exists()


@pytest.mark.parametrize("app", [label_app, rules_app, train_app])
def test_help_and_no_arguments_still_print_the_help(app):
    assert CliRunner().invoke(app, ["--help"]).exit_code == 0
    res = CliRunner().invoke(app, [])
    assert res.exit_code == 2 and "Usage:" in res.output


@pytest.mark.parametrize(("app", "command"), [
    (label_app, []), (label_app, ["world"]), (label_app, ["build"]), (label_app, ["devkit-eval"]),
    (rules_app, []), (rules_app, ["generate"]), (rules_app, ["review"]),
    (train_app, []), (train_app, ["run"]), (train_app, ["export"]), (train_app, ["experiment"]),
])
def test_help_shows_flags_without_a_value_placeholder(app, command):
    """`--quiet <bool>` reads as if the flag took a value; flags are listed bare."""
    res = CliRunner().invoke(app, [*command, "--help"])
    assert res.exit_code == 0 and "--help" in res.output
    assert "<bool>" not in res.output
