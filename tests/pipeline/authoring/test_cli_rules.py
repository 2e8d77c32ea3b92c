"""`shift-rules generate` / `review` end to end against the loopback Ollama stub on the mini world."""

from __future__ import annotations

import json
import shutil
import socket
import tomllib

import numpy as np
import pytest
from typer.testing import CliRunner

from pipeline.authoring.candidates import CandidateStore
from pipeline.cli.rules import app
from tests.pipeline.authoring.conftest import GOOD_RULE, fenced
from tests.pipeline.authoring.ollama_stub import OllamaStub

RULE = "The vehicle must stay on the drivable area."
runner = CliRunner()


def invoke(*args, env=None):
    return runner.invoke(app, [str(a) for a in args], env=env, catch_exceptions=False)


def generate_args(ws, stub, *extra):
    return ["generate", RULE, "--workspace", ws, "--host", stub.url, "--embedder", "hashing",
            "--timeout", "30", *extra]


def store(ws) -> CandidateStore:
    return CandidateStore(ws / "data" / "rule_candidates")


def test_generate_review_approve_label(workspace, minilm_index):
    """The whole path: retrieve (MiniLM) -> stub LLM -> checks -> trial on the mini world ->
    pending -> review --list -> approve -> the labeller's loader runs the rule on real samples."""
    idx, _ = minilm_index
    shutil.copytree(idx.path, workspace / "data" / "rag" / "chroma")  # the session's index
    with OllamaStub(script=fenced(GOOD_RULE)) as s:
        r = invoke("generate", RULE, "--workspace", workspace, "--host", s.url, "--embedder", "minilm")
        assert r.exit_code == 0, r.output
        req = s.chat_requests[0]
    assert "pending review" in r.output
    assert "covered_by" in r.output  # the reply was streamed to the terminal

    # What the LLM was sent: system prompt, the few-shot exchange, the request with retrieval.
    roles = [m["role"] for m in req["messages"]]
    assert roles == ["system", "user", "assistant", "user"]
    assert "def check(ctx: RuleContext)" in req["messages"][2]["content"]  # few-shot code
    assert RULE in req["messages"][3]["content"] and "Map layer `drivable_area`" in req["messages"][3]["content"]

    [cid] = invoke("review", "--list", "--workspace", workspace).output.split("\t")[:1]
    c = store(workspace).load(cid)
    assert c.status == "pending" and c.rule_text == RULE and len(c.attempts) == 1
    assert c.retrieval["embedder"].startswith("minilm:") and c.retrieval["index_rebuilt"] is False
    assert any(p["id"] == "schema:drivable_area" for p in c.retrieval["passages"])
    assert c.llm["model"] == "llama3.3" and c.llm["options"]["seed"] == 0
    assert c.attempts[0]["raw_reply"] == fenced(GOOD_RULE) and c.code == GOOD_RULE
    assert c.trial_world["dataroot"] == "data/worlds/mini"  # the default, relative
    tr = c.trial
    assert tr["ok"] and tr["n_samples"] == 9 and tr["n_anchors"] == 56
    assert len(tr["per_scene"]) == 3
    assert set(tr["agreement"]) == {"drivable_area", "red_light", "right_of_way", "pedestrian_crossing"}
    png = store(workspace).png_path(cid)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    r = invoke("review", cid, "--approve", "--reviewer", "alice", "--rule-id", "stay_on_road",
               "--rule-set", "drivability", "--workspace", workspace)
    assert r.exit_code == 0, r.output
    meta = tomllib.loads((workspace / "rules" / "stay_on_road.toml").read_text())
    assert meta["text"] == RULE and meta["rule_set"] == "drivability"
    assert meta["provenance"]["source"] == "llm" and meta["provenance"]["approved_by"] == "alice"
    assert meta["provenance"]["candidate_id"] == cid and meta["provenance"]["model"] == "llama3.3"
    assert (workspace / "rules" / "stay_on_road.py").read_text() == GOOD_RULE
    # Signed with the reviewer's key (created on this first approval, outside the workspace).
    from pipeline.rulekit.trust import local_signer

    assert meta["approval"]["key_id"] == local_signer(create=False).key_id
    assert f"sha256 {meta['sha256']}" in r.output and f"rule text: {RULE}" in r.output
    assert store(workspace).load(cid).status == "approved"
    assert invoke("review", "--list", "--workspace", workspace).stdout == ""  # the TSV list: empty

    # Label: the labeller's hash-checking loader + ContextBuilder on the trial samples gives the
    # very labels the sandboxed trial reported.
    from nuscenes import NuScenes
    from nuscenes.prediction import PredictHelper

    from pipeline.authoring.trial import trial_anchors
    from pipeline.rulekit.context import ContextBuilder
    from pipeline.rulekit.loader import load_rules, run_rule

    [rule] = load_rules(workspace / "rules", select=["stay_on_road"])
    root = workspace / "data" / "worlds" / "mini"
    nusc = NuScenes("v1.0-mini", dataroot=str(root), verbose=False)
    builder = ContextBuilder(nusc, PredictHelper(nusc))
    for row in tr["per_sample"][:3]:
        ctx = builder.build(row["instance_token"], row["sample_token"], trial_anchors())
        labels = run_rule(rule, ctx)
        np.testing.assert_array_equal(labels, np.array([ch == "1" for ch in row["compliant"]]))

    # And the dataset build picks the approved rule up (a quick, limited build).
    from pipeline.cli.label import app as label_app

    out = workspace / "data" / "artifacts"
    r = runner.invoke(label_app, ["build", "--dataroot", str(root), "--out", str(out),
                                  "--rules-dir", str(workspace / "rules"), "--raster", "test",
                                  "--anchors-k", "16", "--workers", "0", "--limit", "40", "--quiet"])
    assert r.exit_code == 0, r.output
    [ds] = [d for d in out.glob("ds-*") if (d / "manifest.json").is_file()]
    manifest = json.loads((ds / "manifest.json").read_text())
    assert {"id": "stay_on_road", "sha256": meta["sha256"]}.items() <= next(
        x for x in manifest["rules"] if x["id"] == "stay_on_road").items()
    assert list((ds / "labels").glob("split=*/rule=stay_on_road/*.parquet"))


def test_repair_rounds_feed_findings_back(workspace):
    bad_import = fenced("import os\nimport numpy as np\n\ndef check(ctx):\n    return np.ones(ctx.num_anchors, dtype=bool)\n")
    bad_shape = fenced("import numpy as np\n\ndef check(ctx):\n    return np.ones(3, dtype=bool)\n")
    with OllamaStub(script=[bad_import, "I think the answer is obvious.", bad_shape, fenced(GOOD_RULE)]) as s:
        r = invoke(*generate_args(workspace, s, "--max-attempts", "4", "--quiet"))
        assert r.exit_code == 0, r.output
        chats = s.chat_requests
    assert len(chats) == 4
    # Each round sees its previous reply and the findings that rejected it.
    last = chats[3]["messages"]
    assert [m["role"] for m in last[-6:]] == ["assistant", "user"] * 3
    assert "forbidden-import" in last[-5]["content"] and "import of 'os'" in last[-5]["content"]
    assert "no-code-block" in last[-3]["content"]
    assert "check returned bool[3], expected a numpy bool array of shape [56]" in last[-1]["content"]
    [c] = store(workspace).list()
    assert c.status == "pending" and len(c.attempts) == 4 and c.code == GOOD_RULE
    assert [bool(a["trial"].get("ok")) for a in c.attempts] == [False, False, False, True]


def test_all_attempts_fail_stores_failed_candidate_and_refuses_approval(workspace):
    bad = fenced("import numpy as np\n\ndef check(ctx):\n    return [True] * ctx.num_anchors\n")
    with OllamaStub(script=bad) as s:
        r = invoke(*generate_args(workspace, s, "--max-attempts", "2", "--quiet"))
    assert r.exit_code == 1  # the command ran; the code did not pass its checks
    assert "no attempt passed" in r.output
    [c] = store(workspace).list()
    assert c.status == "failed" and len(c.attempts) == 2
    assert any("WrongReturnType" in f["message"] for f in c.findings)
    r = invoke("review", c.id, "--approve", "--workspace", workspace)
    assert r.exit_code == 1 and "did not pass its checks" in r.output
    assert not (workspace / "rules" / f"{c.id}.py").exists()
    assert sorted(p.stem for p in (workspace / "rules").glob("*.py")) == [
        "drivable_area", "pedestrian_crossing", "red_light", "right_of_way"]


def _free_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_missing_server_is_one_clear_error(workspace):
    r = invoke("generate", RULE, "--workspace", workspace, "--host", f"127.0.0.1:{_free_port()}",
               "--embedder", "hashing")
    assert r.exit_code == 2
    assert "ollama serve" in r.output and "OLLAMA_HOST" in r.output
    assert "Traceback" not in r.output
    assert store(workspace).ids() == []


def test_missing_server_from_environment(workspace):
    r = invoke("generate", RULE, "--workspace", workspace, "--embedder", "hashing",
               env={"OLLAMA_HOST": f"127.0.0.1:{_free_port()}"})
    assert r.exit_code == 2 and "ollama serve" in r.output


def test_missing_model_is_one_clear_error(workspace, stub):
    r = invoke(*generate_args(workspace, stub, "--model", "codellama:70b"))
    assert r.exit_code == 2
    assert "ollama pull codellama:70b" in r.output and "Traceback" not in r.output
    assert store(workspace).ids() == []


def test_timeout_is_one_clear_error(workspace):
    with OllamaStub(delay_s=2.0) as s:
        r = invoke("generate", RULE, "--workspace", workspace, "--host", s.url, "--embedder",
                   "hashing", "--timeout", "1")
    assert r.exit_code == 2 and "did not answer within 1 s" in r.output


def test_bad_dataroot_names_the_fix(workspace, stub, tmp_path):
    r = invoke(*generate_args(workspace, stub, "--dataroot", tmp_path / "nowhere"))
    assert r.exit_code == 2 and "--dataroot" in r.output and "v1.0-mini" in r.output


def test_reject_with_reason(workspace, pending):
    cid = pending
    r = invoke("review", cid, "--reject", "--workspace", workspace)
    assert r.exit_code == 2 and "needs a reason" in r.output
    r = invoke("review", cid, "--reject", "--reason", "ignores the footprint", "--reviewer", "bob",
               "--workspace", workspace)
    assert r.exit_code == 0
    c = store(workspace).load(cid)
    assert c.status == "rejected" and c.history[-1] == {**c.history[-1], "action": "rejected",
                                                        "by": "bob", "reason": "ignores the footprint"}
    assert invoke("review", "--list", "--workspace", workspace).stdout == ""  # the TSV list: empty
    assert cid in invoke("review", "--list", "--all", "--workspace", workspace).output
    assert invoke("review", cid, "--approve", "--workspace", workspace).exit_code == 2


def test_edit_requires_recheck_then_approves_the_edited_code(workspace, pending):
    cid = pending
    py = store(workspace).dir(cid) / "candidate.py"
    edited = GOOD_RULE.replace("covered_by", "within")
    py.write_text(edited)  # what $EDITOR would do
    r = invoke("review", cid, "--approve", "--workspace", workspace)
    assert r.exit_code == 2 and "--recheck" in r.output
    r = invoke("review", cid, "--recheck", "--workspace", workspace)
    assert r.exit_code == 0, r.output
    r = invoke("review", cid, "--approve", "--rule-id", "on_road_within", "--workspace", workspace)
    assert r.exit_code == 0, r.output
    assert (workspace / "rules" / "on_road_within.py").read_text() == edited
    c = store(workspace).load(cid)
    assert [h["action"] for h in c.history] == ["generated", "edited-rechecked", "approved"]


def test_interactive_review_edit_and_approve(workspace, pending, monkeypatch, tmp_path):
    """The rich review loop: edit in $EDITOR (a script here), re-check, approve."""
    import io
    import sys

    from rich.console import Console

    from pipeline.authoring import review
    from pipeline.authoring.workspace import Workspace

    cid = pending
    editor = tmp_path / "editor.py"
    editor.write_text("import sys, pathlib\np = pathlib.Path(sys.argv[1])\n"
                      "p.write_text(p.read_text().replace('covered_by', 'within'))\n")
    monkeypatch.setenv("EDITOR", f"{sys.executable} {editor}")
    answers = iter(["e", "a", "carol", "edited_rule", "drivability"])
    monkeypatch.setattr("rich.prompt.Prompt.ask", lambda *a, **k: next(answers))
    out = io.StringIO()
    n = review.interactive(Console(file=out, width=120), store(workspace),
                           Workspace.resolve(workspace))
    assert n == 1
    text = out.getvalue()
    assert "covered_by" in text and "fraction compliant" in text and "trial.png" in text
    meta = tomllib.loads((workspace / "rules" / "edited_rule.toml").read_text())
    assert meta["provenance"]["approved_by"] == "carol"
    assert "within" in (workspace / "rules" / "edited_rule.py").read_text()
    assert store(workspace).load(cid).status == "approved"


def test_approve_refuses_to_overwrite_a_shipped_rule(workspace, pending):
    cid = pending
    r = invoke("review", cid, "--approve", "--rule-id", "drivable_area", "--workspace", workspace)
    assert r.exit_code == 2 and "already exists" in r.output


def test_candidate_json_is_complete_and_valid_json(workspace, pending):
    cid = pending
    data = json.loads((store(workspace).dir(cid) / "candidate.json").read_text())
    for key in ("rule_text", "retrieval", "prompt", "llm", "attempts", "code", "findings", "trial", "status"):
        assert data[key] or key == "findings"
    assert data["prompt"]["prompts_sha256"] and data["prompt"]["messages"][0]["role"] == "system"


@pytest.mark.parametrize("args", [["review", "--list", "--approve"], ["review", "--approve"]])
def test_review_usage_errors(workspace, args):
    assert invoke(*args, "--workspace", workspace).exit_code == 2


def test_corrupt_or_unknown_candidate_is_one_clear_error(workspace, pending):
    path = store(workspace).dir(pending) / "candidate.json"
    path.write_text(path.read_text()[:100])
    r = invoke("review", pending, "--approve", "--workspace", workspace)
    assert r.exit_code == 2 and "is corrupt" in r.output and "Traceback" not in r.output
    r = invoke("review", "no-such-candidate", "--reject", "--reason", "x", "--workspace", workspace)
    assert r.exit_code == 2 and "no candidate 'no-such-candidate'" in r.output


def test_index_command_reports_and_queries(workspace):
    r = invoke("index", "--workspace", workspace, "--embedder", "hashing", "--query",
               "stop at the stop sign", "--k", "3")
    assert r.exit_code == 0, r.output
    assert "embedder hashing:blake2b-v1:512" in r.output and "rebuilt" in r.output
    assert "schema:stop_line" in r.output
    r = invoke("index", "--workspace", workspace, "--embedder", "hashing")
    assert "up to date" in r.output


def test_corrupt_trial_world_is_one_clear_error(workspace, stub, mini_world, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(mini_world, broken)
    (broken / "v1.0-mini" / "sample.json").write_text("[{not json")
    r = invoke(*generate_args(workspace, stub, "--dataroot", broken))
    assert r.exit_code == 2 and "cannot load the trial world" in r.output
    assert "Traceback" not in r.output and stub.chat_requests == []


@pytest.mark.parametrize("record", [
    {"id": 5, "rule_text": ["a"], "status": 7, "attempts": "x"},
    {"id": "c5", "rule_text": "a", "status": "pending", "attempts": ["x"]},
    {"id": "c5", "rule_text": "a", "status": "unheard-of"},
    [1, 2],
])
def test_candidate_with_wrong_field_types_is_one_corrupt_line(workspace, record):
    d = workspace / "data" / "rule_candidates" / "c5"
    d.mkdir(parents=True)
    (d / "candidate.json").write_text(json.dumps(record))
    for args in (["review", "--list"], ["review", "c5"]):
        r = runner.invoke(app, [*args, "--workspace", str(workspace)])
        assert r.exit_code == 2, (args, r.output, r.exception)
        assert "is corrupt" in r.output and "candidate.json" in r.output and "Traceback" not in r.output, r.output
