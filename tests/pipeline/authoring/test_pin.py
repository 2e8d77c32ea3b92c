"""`shift-rules pin`: a hand-edited rule is refused by the loader until a reviewer re-pins it."""

import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipeline.cli.rules import app
from pipeline.rulekit.loader import RuleIntegrityError, load_rules, read_meta

REPO = Path(__file__).resolve().parents[3]


@pytest.fixture()
def workspace(tmp_path: Path) -> Path:
    shutil.copytree(REPO / "rules", tmp_path / "rules")
    return tmp_path


def test_pin_reapproves_an_edited_rule(workspace: Path) -> None:
    rules = workspace / "rules"
    old = read_meta(rules / "drivable_area.toml")
    (rules / "drivable_area.py").write_text((rules / "drivable_area.py").read_text() + "\n# reviewed edit\n")
    with pytest.raises(RuleIntegrityError):
        load_rules(rules, select=["drivable_area"])

    res = CliRunner().invoke(app, ["pin", "drivable_area", "--reviewer", "alice", "--workspace", str(workspace)])
    assert res.exit_code == 0, res.output
    meta = read_meta(rules / "drivable_area.toml")
    assert meta["provenance"]["approved_by"] == "alice"
    assert meta["provenance"]["previous_sha256"] == old["sha256"]
    assert meta["text"] == old["text"] and meta["rule_set"] == old["rule_set"]
    (rule,) = load_rules(rules, select=["drivable_area"])
    assert rule.sha256 == meta["sha256"] != old["sha256"]


def test_pin_refuses_code_that_fails_static_checks(workspace: Path) -> None:
    rules = workspace / "rules"
    before = (rules / "drivable_area.toml").read_bytes()
    (rules / "drivable_area.py").write_text("import os\n\ndef check(ctx):\n    os.system('true')\n    return ctx.all_compliant()\n")
    res = CliRunner().invoke(app, ["pin", "drivable_area", "--reviewer", "alice", "--workspace", str(workspace)])
    assert res.exit_code != 0
    assert "static checks" in res.output
    assert (rules / "drivable_area.toml").read_bytes() == before
