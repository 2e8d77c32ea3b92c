"""`shift-rules pin`: a hand-edited rule is refused by the loader until a reviewer re-pins it;
pin runs the static check *and* the sandboxed trial, signs, and never rewrites what it keeps."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipeline.cli.rules import app
from pipeline.rulekit.loader import RuleIntegrityError, load_rules, read_meta
from tests.pipeline.authoring.conftest import GOOD_RULE


def pin(workspace: Path, *args: str):
    return CliRunner().invoke(app, ["pin", *args, "--workspace", str(workspace)])


def test_pin_reapproves_an_edited_rule(workspace: Path, keys_dir: Path) -> None:
    rules = workspace / "rules"
    old = read_meta(rules / "drivable_area.toml")
    (rules / "drivable_area.py").write_text((rules / "drivable_area.py").read_text() + "\n# reviewed edit\n")
    with pytest.raises(RuleIntegrityError, match="shift-rules pin drivable_area --reviewer"):
        load_rules(rules, select=["drivable_area"])

    res = pin(workspace, "drivable_area", "--reviewer", "alice")
    assert res.exit_code == 0, res.output
    assert "static check and trial passed" in res.output
    meta = read_meta(rules / "drivable_area.toml")
    assert meta["provenance"]["approved_by"] == "alice"
    assert meta["provenance"]["previous_sha256"] == old["sha256"]
    assert meta["text"] == old["text"] and meta["rule_set"] == old["rule_set"]
    # Signed with the local key (created on this first approval, outside the workspace).
    assert (keys_dir / "signing.key").is_file() and meta["approval"]["key_id"] != old["approval"]["key_id"]
    (rule,) = load_rules(rules, select=["drivable_area"])
    assert rule.sha256 == meta["sha256"] != old["sha256"]


def test_pin_refuses_code_that_fails_static_checks(workspace: Path) -> None:
    rules = workspace / "rules"
    before = (rules / "drivable_area.toml").read_bytes()
    (rules / "drivable_area.py").write_text("import os\n\ndef check(ctx):\n    os.system('true')\n    return ctx.all_compliant()\n")
    res = pin(workspace, "drivable_area", "--reviewer", "alice")
    assert res.exit_code != 0
    assert "static checks" in res.output
    assert (rules / "drivable_area.toml").read_bytes() == before


@pytest.mark.parametrize("body", [
    "    return np.ones(3, dtype=bool)\n",                      # wrong shape
    "    return [True] * ctx.num_anchors\n",                     # not an array
    "    if ctx.num_anchors > 0:\n        raise ValueError('boom')\n    return ctx.all_compliant()\n",  # fails at run time
])
def test_pin_reruns_the_trial(workspace: Path, body: str) -> None:
    """Code that passes the static check but fails the sandboxed trial cannot be pinned."""
    rules = workspace / "rules"
    before = (rules / "drivable_area.toml").read_bytes()
    code = f'"""Edited."""\nimport numpy as np\n\n\ndef check(ctx):\n{body}'
    from pipeline.authoring.static_check import check_source, errors

    assert not errors(check_source(code))  # only the trial can reject it
    (rules / "drivable_area.py").write_text(code)
    res = pin(workspace, "drivable_area", "--reviewer", "alice")
    assert res.exit_code == 1, res.output
    assert "fails the sandboxed trial, not pinned" in res.output
    assert (rules / "drivable_area.toml").read_bytes() == before
    with pytest.raises(RuleIntegrityError):
        load_rules(rules, select=["drivable_area"])


def test_pin_a_new_hand_written_rule(workspace: Path) -> None:
    rules = workspace / "rules"
    (rules / "keep_on_road.py").write_text(GOOD_RULE)
    with pytest.raises(RuleIntegrityError, match="metadata file is missing"):
        load_rules(rules, select=["keep_on_road"])
    res = pin(workspace, "keep_on_road", "--reviewer", "dora")
    assert res.exit_code == 2 and "--text" in res.output and "--rule-set" in res.output
    assert not (rules / "keep_on_road.toml").exists()

    res = pin(workspace, "keep_on_road", "--reviewer", "dora", "--text", "Stay on the road.",
              "--rule-set", "drivability")
    assert res.exit_code == 0, res.output
    assert "new rule pinned" in res.output
    (rule,) = load_rules(rules, select=["keep_on_road"])
    assert rule.source == GOOD_RULE.encode() and rule.rule_set == "drivability"
    assert rule.text == "Stay on the road."
    assert rule.provenance["source"] == "hand-written"
    assert rule.provenance["approved_by"] == rule.provenance["author"] == "dora"
    assert "previous_sha256" not in rule.provenance
    # The whole rules dir loads (the labeller's view).
    assert "keep_on_road" in [r.id for r in load_rules(rules)]


def test_pin_new_rule_that_fails_the_trial_writes_nothing(workspace: Path) -> None:
    rules = workspace / "rules"
    (rules / "bad_rule.py").write_text("import numpy as np\n\ndef check(ctx):\n    return np.ones(3, dtype=bool)\n")
    res = pin(workspace, "bad_rule", "--reviewer", "dora", "--text", "x", "--rule-set", "stop")
    assert res.exit_code == 1 and "trial" in res.output
    assert not (rules / "bad_rule.toml").exists()


def test_pin_keeps_crlf_bytes_and_does_not_rewrite_an_unchanged_rule(workspace: Path) -> None:
    rules = workspace / "rules"
    py, toml = rules / "red_light.py", rules / "red_light.toml"
    crlf = py.read_bytes().replace(b"\r\n", b"\n").replace(b"\n", b"\r\n")
    py.write_bytes(crlf)
    res = pin(workspace, "red_light", "--reviewer", "erin")
    assert res.exit_code == 0, res.output
    assert py.read_bytes() == crlf  # the bytes checked are the bytes pinned, exactly
    assert read_meta(toml)["sha256"] == hashlib.sha256(crlf).hexdigest()
    (rule,) = load_rules(rules, select=["red_light"])
    assert rule.source == crlf

    st_py, st_toml, toml_bytes = py.stat(), toml.stat(), toml.read_bytes()
    res = pin(workspace, "red_light", "--reviewer", "erin")
    assert res.exit_code == 0, res.output
    assert "unchanged" in res.output and "nothing to pin" in res.output
    assert py.read_bytes() == crlf and toml.read_bytes() == toml_bytes
    assert (py.stat().st_mtime_ns, py.stat().st_ino) == (st_py.st_mtime_ns, st_py.st_ino)
    assert (toml.stat().st_mtime_ns, toml.stat().st_ino) == (st_toml.st_mtime_ns, st_toml.st_ino)


def test_pin_unchanged_shipped_rule_is_a_no_op(workspace: Path, keys_dir: Path) -> None:
    rules = workspace / "rules"
    before = {p.name: p.read_bytes() for p in rules.iterdir()}
    res = pin(workspace, "right_of_way", "--reviewer", "erin")
    assert res.exit_code == 0 and "unchanged" in res.output, res.output
    assert {p.name: p.read_bytes() for p in rules.iterdir()} == before
    assert not (keys_dir / "signing.key").exists()  # nothing was signed


def test_pin_reapproves_a_hand_rehashed_rule(workspace: Path) -> None:
    """Same bytes as pinned, but the pin is a hand re-hash (no valid approval): `pin` re-runs
    the checks and signs it, with the reason."""
    rules = workspace / "rules"
    py, toml = rules / "drivable_area.py", rules / "drivable_area.toml"
    py.write_bytes(py.read_bytes() + b"\n# tweak\n")
    old = read_meta(toml)["sha256"]
    toml.write_text(toml.read_text().replace(old, hashlib.sha256(py.read_bytes()).hexdigest()))
    with pytest.raises(RuleIntegrityError, match="not an approval"):
        load_rules(rules, select=["drivable_area"])
    res = pin(workspace, "drivable_area", "--reviewer", "alice")
    assert res.exit_code == 0, res.output
    assert "re-approved" in res.output and "does not verify" in res.output
    load_rules(rules, select=["drivable_area"])


def _error_lines(output: str) -> list[str]:
    return [line for line in output.splitlines() if line.startswith("error:")]


def test_pin_new_rule_refuses_an_unknown_rule_set_with_one_line(workspace: Path, monkeypatch) -> None:
    """An unknown --rule-set: exit 2, one `error:` line naming the known sets, before any check."""
    from pipeline.authoring import review

    monkeypatch.setattr(review, "full_check", lambda *a, **k: pytest.fail("checks ran for an unknown set"))
    rules = workspace / "rules"
    (rules / "keep_on_road.py").write_text(GOOD_RULE)
    for bad in ("speed", "unified", " "):
        res = pin(workspace, "keep_on_road", "--reviewer", "dora", "--text", "Stay on the road.",
                  "--rule-set", bad)
        assert res.exit_code == 2, res.output
        (line,) = _error_lines(res.output)
        assert "drivability, stop, generated" in line or "--rule-set SET" in line, line
        assert not (rules / "keep_on_road.toml").exists()
    res = pin(workspace, "keep_on_road", "--reviewer", "dora", "--text", "x", "--rule-set", "speed")
    assert "unknown rule set 'speed'" in res.output and "nothing pinned" in res.output


def test_pin_new_rule_runs_the_static_check(workspace: Path) -> None:
    """A brand-new rule (no .toml) gets the full checks too: the static check refuses it (exit 1)."""
    rules = workspace / "rules"
    (rules / "sneaky.py").write_text("import os\n\ndef check(ctx):\n    os.system('true')\n    return ctx.all_compliant()\n")
    res = pin(workspace, "sneaky", "--reviewer", "dora", "--text", "x", "--rule-set", "stop")
    assert res.exit_code == 1, res.output
    assert "static checks" in res.output and not (rules / "sneaky.toml").exists()


def test_pin_new_rule_in_the_new_rule_set_is_labelled_by_the_build_grouping(workspace: Path) -> None:
    from pipeline.rulekit.rule_sets import group_rule_ids

    rules = workspace / "rules"
    (rules / "keep_on_road.py").write_text(GOOD_RULE)
    res = pin(workspace, "keep_on_road", "--reviewer", "dora", "--text", "Stay on the road.",
              "--rule-set", "generated")
    assert res.exit_code == 0, res.output
    sets = group_rule_ids(load_rules(rules))
    assert list(sets) == ["drivability", "stop", "generated"] and sets["generated"] == ["keep_on_road"]


def test_pin_moves_a_rule_approved_in_an_unknown_set_into_a_known_one(workspace: Path) -> None:
    """A rule signed in a set that is no longer known: the loader refuses it; `pin` without
    --rule-set refuses too (one line, exit 2), `pin --rule-set stop` re-checks and re-signs it."""
    from tests.pipeline.rulekit.test_rule_sets import sign_into_set

    rules = workspace / "rules"
    sign_into_set(rules, "old_rule", "speed")
    with pytest.raises(RuleIntegrityError, match="unknown rule set 'speed'"):
        load_rules(rules, select=["old_rule"])
    before = (rules / "old_rule.toml").read_bytes()
    res = pin(workspace, "old_rule", "--reviewer", "erin")
    assert res.exit_code == 2, res.output
    (line,) = _error_lines(res.output)
    assert "old_rule.toml records an unknown rule set 'speed'" in line and "drivability, stop, generated" in line
    assert (rules / "old_rule.toml").read_bytes() == before
    res = pin(workspace, "old_rule", "--reviewer", "erin", "--rule-set", "stop")
    assert res.exit_code == 0, res.output
    (rule,) = load_rules(rules, select=["old_rule"])
    assert rule.rule_set == "stop" and rule.provenance["approved_by"] == "erin"
