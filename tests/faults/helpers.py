"""What the `shift-train` fault tests share: the CLI runner, the tiny-model overrides, the
one-line-error check."""

from __future__ import annotations

from pathlib import Path

from typer.testing import CliRunner

from tests.model.training.helpers import TINY

runner = CliRunner()
SETS = [x for s in TINY for x in ("--set", s)]  # the tiny model, as --set options
REPO = Path(__file__).resolve().parents[2]


def one_line(res, code: int = 2, *needles: str) -> str:
    """``res`` (a CliRunner result) exited ``code`` with one line of output, no traceback,
    holding every one of ``needles``; returns that line."""
    assert res.exit_code == code, res.output
    out = res.output.strip()
    assert "Traceback" not in out and len(out.splitlines()) == 1, out
    for n in needles:
        assert n in out, out
    return out
