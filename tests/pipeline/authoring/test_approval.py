"""Approval binds what was seen: a candidate is content-addressed, `review` shows and
`--approve` pins the same bytes, the verdict is recomputed at approval (never read from the
editable record), and what the reviewer sees is escaped."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipeline.authoring import review
from pipeline.authoring.candidates import CandidateStore
from pipeline.cli.rules import app
from pipeline.rulekit.loader import load_rules, read_meta
from tests.pipeline.authoring.conftest import GOOD_RULE

runner = CliRunner()
#: Passes the static check, fails the trial (not a numpy array).
FAILING = "import numpy as np\n\n\ndef check(ctx):\n    return [True] * ctx.num_anchors\n"
#: Passes both, but is not what the reviewer was shown.
OTHER = GOOD_RULE.replace("covered_by", "within")


def invoke(*args):
    return runner.invoke(app, [str(a) for a in args], catch_exceptions=False)


def store(ws: Path) -> CandidateStore:
    return CandidateStore(ws / "data" / "rule_candidates")


def forge(ws: Path, cid: str, code: str, **record) -> None:
    """An attacker with write access to the workspace: new candidate.py and a record that
    claims it passed (consistent hash, clean findings, an ok trial copied from a real one)."""
    d = store(ws).dir(cid)
    (d / "candidate.py").write_bytes(code.encode())
    data = json.loads((d / "candidate.json").read_text())
    data.update({"code": code, "code_sha256": hashlib.sha256(code.encode()).hexdigest(),
                 "findings": [], "status": "pending", **record})
    data["trial"]["ok"] = True
    (d / "candidate.json").write_text(json.dumps(data))


def shown_sha(output: str) -> str:
    m = re.search(r"candidate\.py sha256: ([0-9a-f]{64})", output)
    assert m, output
    return m.group(1)


def test_forged_verdict_does_not_approve_a_failing_candidate(workspace, pending):
    forge(workspace, pending, FAILING)
    c = store(workspace).load(pending)
    assert c.passed and c.status == "pending"  # the record says so
    r = invoke("review", pending, "--approve", "--rule-id", "forged", "--workspace", workspace)
    assert r.exit_code == 1  # the checks failed (not a usage error)
    assert "did not pass its checks, re-run at approval" in r.output
    assert not (workspace / "rules" / "forged.py").exists()
    assert not (workspace / "rules" / "forged.toml").exists()
    c = store(workspace).load(pending)
    assert c.status == "failed" and not c.trial.get("ok")  # the record now tells the truth
    assert c.history[-1]["action"] == "approval-refused"


def test_swap_between_show_and_approve_is_refused(workspace, pending):
    shown = invoke("review", pending, "--workspace", workspace)
    assert shown.exit_code == 0, shown.output
    sha = shown_sha(shown.output)
    assert sha == hashlib.sha256(GOOD_RULE.encode()).hexdigest()
    assert f"--approve --sha256 {sha[:16]}" in shown.output

    forge(workspace, pending, OTHER)  # swapped after the reviewer looked, record made consistent
    r = invoke("review", pending, "--approve", "--sha256", sha[:16], "--rule-id", "swapped",
               "--workspace", workspace)
    assert r.exit_code == 2 and "changed after it was shown" in r.output
    assert not (workspace / "rules" / "swapped.py").exists()

    # What is shown now can be approved, and exactly that is pinned.
    again = invoke("review", pending, "--workspace", workspace)
    sha2 = shown_sha(again.output)
    r = invoke("review", pending, "--approve", "--sha256", sha2[:12], "--rule-id", "seen",
               "--workspace", workspace)
    assert r.exit_code == 0, r.output
    assert (workspace / "rules" / "seen.py").read_bytes() == OTHER.encode()
    assert read_meta(workspace / "rules" / "seen.toml")["sha256"] == sha2


@pytest.mark.parametrize("bad,why", [("abc", "at least 8 hex digits"),
                                     ("zz" * 8, "at least 8 hex digits"),
                                     ("0" * 64, "changed after it was shown")])
def test_sha256_option_is_validated(workspace, pending, bad, why):
    r = invoke("review", pending, "--approve", "--sha256", bad, "--workspace", workspace)
    assert r.exit_code == 2 and why in r.output, r.output
    assert not any(p.stem not in {"drivable_area", "pedestrian_crossing", "red_light", "right_of_way"}
                   for p in (workspace / "rules").glob("*.py"))


def test_pinned_bytes_are_the_trial_checked_bytes(workspace, pending, monkeypatch):
    """candidate.py is replaced while the approval's trial runs: the bytes written to rules/
    are the ones the trial checked (read once), not the file's new content."""
    checked: list[str] = []
    real = review.check_and_trial
    py = store(workspace).code_path(pending)

    def racing(code, *a, **k):
        checked.append(code)
        py.write_text(FAILING)  # the swap, mid-approval
        return real(code, *a, **k)

    monkeypatch.setattr(review, "check_and_trial", racing)
    r = invoke("review", pending, "--approve", "--rule-id", "raced", "--workspace", workspace)
    assert r.exit_code == 0, r.output
    assert checked == [GOOD_RULE]  # the trial ran at approval, on the shown bytes
    (rule,) = load_rules(workspace / "rules", select=["raced"])
    assert rule.source == GOOD_RULE.encode() == checked[0].encode()
    assert (workspace / "rules" / "raced.py").read_bytes() == GOOD_RULE.encode()


def test_approval_reruns_the_trial_on_the_approved_bytes(workspace, pending, monkeypatch):
    calls: list[str] = []
    real = review.check_and_trial
    monkeypatch.setattr(review, "check_and_trial", lambda code, *a, **k: (calls.append(code), real(code, *a, **k))[1])
    r = invoke("review", pending, "--approve", "--rule-id", "fresh", "--workspace", workspace)
    assert r.exit_code == 0, r.output
    assert calls == [GOOD_RULE]
    meta = read_meta(workspace / "rules" / "fresh.toml")
    assert meta["approval"]["key_id"] and meta["sha256"] == hashlib.sha256(GOOD_RULE.encode()).hexdigest()
    assert f"sha256 {meta['sha256']}" in r.output


def test_interactive_review_approves_the_bytes_it_showed(workspace, pending, monkeypatch):
    import io

    from rich.console import Console

    from pipeline.authoring.workspace import Workspace

    py = store(workspace).code_path(pending)

    def ask(prompt, *a, **k):
        if "[a]pprove" in str(prompt):
            py.write_text(OTHER)  # swapped while the reviewer reads the screen
            return "a"
        return {"reviewer": "carol", "rule id": "as_shown", "rule set": "drivability"}[str(prompt)]

    monkeypatch.setattr("rich.prompt.Prompt.ask", ask)
    out = io.StringIO()
    n = review.interactive(Console(file=out, width=120), store(workspace), Workspace.resolve(workspace))
    assert n == 1, out.getvalue()
    assert (workspace / "rules" / "as_shown.py").read_bytes() == GOOD_RULE.encode()
    assert hashlib.sha256(GOOD_RULE.encode()).hexdigest() in out.getvalue()


HIDDEN = GOOD_RULE.replace(
    "def check(ctx: RuleContext) -> np.ndarray:\n",
    "def check(ctx: RuleContext) -> np.ndarray:\n"
    "    # \x1b[8mhidden\x1b[0m \x1b[1A\x1b[2K\r\u202eevil\u202c \u2066x\u2069\u200b\n"
    "    s = 'tab\there\x07\x00'\u2028\n",
)


def test_escape_sequences_in_the_source_are_shown_escaped(workspace, pending):
    forge(workspace, pending, HIDDEN, rule_text="Stay on the road\x1b]0;pwned\x07",
          findings=[{"line": 1, "severity": "warning", "code": "x\x1b[31m", "message": "m\x1b[2J"}])
    for args in (["review", pending], ["review", "--list"], ["review", "--list", "--all"]):
        r = invoke(*args, "--workspace", workspace)
        assert r.exit_code == 0, r.output
        for raw in ("\x1b", "\x07", "\x00", "\u202e", "\u202c", "\u2066", "\u2069", "\u200b", "\u2028", "\r"):
            assert raw not in r.output, (args, repr(raw))
    r = invoke("review", pending, "--workspace", workspace)
    out = r.output
    assert "\\x1b[8mhidden\\x1b[0m" in out and "\\u202eevil" in out and "\\t" in out
    assert "warning:" in out and "shown escaped" in out
    # Lines are Python's lines: the comment is line 9; a lone CR ends it (as for the tokenizer).
    assert re.search(r"\b9 +# \\x1b\[8mhidden.*\\r *\n +10 \\u202eevil", out), out


def test_show_warns_when_candidate_py_is_not_the_checked_code(workspace, pending):
    store(workspace).code_path(pending).write_text(OTHER)
    r = invoke("review", pending, "--workspace", workspace)
    assert "differs from the code the findings and trial" in r.output
    assert shown_sha(r.output) == hashlib.sha256(OTHER.encode()).hexdigest()


def _error_lines(output: str) -> list[str]:
    return [line for line in output.splitlines() if line.startswith("error:")]


def test_approve_refuses_an_unknown_rule_set_before_any_check(workspace, pending, monkeypatch):
    """One `error:` line naming the known sets, exit 2; the checks never ran, nothing written."""
    monkeypatch.setattr(review, "full_check", lambda *a, **k: pytest.fail("checks ran for an unknown set"))
    before = sorted(p.name for p in (workspace / "rules").iterdir())
    r = invoke("review", pending, "--approve", "--rule-id", "new_rule", "--rule-set", "speed",
               "--workspace", workspace)
    assert r.exit_code == 2, r.output
    (line,) = _error_lines(r.output)
    assert "unknown rule set 'speed'" in line and "drivability, stop, generated" in line
    assert sorted(p.name for p in (workspace / "rules").iterdir()) == before
    assert store(workspace).load(pending).status == "pending"


def test_approve_without_a_rule_set_puts_the_rule_in_the_new_rule_set(workspace, pending):
    from pipeline.rulekit.rule_sets import NEW_RULE_SET

    r = invoke("review", pending, "--approve", "--rule-id", "new_rule", "--workspace", workspace)
    assert r.exit_code == 0, r.output
    (rule,) = load_rules(workspace / "rules", select=["new_rule"])
    assert rule.rule_set == NEW_RULE_SET == "generated"
    assert store(workspace).load(pending).rule["rule_set"] == "generated"
