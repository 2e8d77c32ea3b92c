"""Ctrl-C in every `shift-rules` command: one line saying what was kept and how to go on, exit
130, no traceback, no rule process left running, nothing half-written where a reader would take
it as complete. The interrupt is a KeyboardInterrupt raised inside a function the command calls."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import psutil
import pytest
from typer.testing import CliRunner

from pipeline.authoring.candidates import CandidateStore
from pipeline.cli.rules import app
from pipeline.rulekit.loader import RuleIntegrityError, load_rules
from tests.pipeline.authoring.conftest import GOOD_RULE, RULE, fenced
from tests.pipeline.authoring.ollama_stub import OllamaStub

BAD_IMPORT = fenced("import os\nimport numpy as np\n\ndef check(ctx):\n    return np.ones(ctx.num_anchors, dtype=bool)\n")


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def interrupted_line(r) -> str:
    """The one line a Ctrl-C leaves on stderr (exit 130, no traceback)."""
    assert r.exit_code == 130, r.output
    assert "Traceback" not in r.output, r.output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("interrupted: "), r.stderr
    return lines[0]


def snapshot(d: Path) -> dict[str, str]:
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(d.rglob("*")) if p.is_file()}


def no_temps(d: Path) -> None:
    assert not [p for p in d.rglob(".*") if ".tmp" in p.name], list(d.rglob(".*"))


REAL_REPLACE = os.replace


def interrupt_on_replace(monkeypatch, name: str) -> None:
    """Ctrl-C just before the atomic rename of a file called ``name`` (its temp file is written)."""

    def replace(src, dst, *a, **kw):
        if Path(dst).name == name:
            raise KeyboardInterrupt
        return REAL_REPLACE(src, dst, *a, **kw)

    monkeypatch.setattr(os, "replace", replace)


def test_generate_interrupted_in_the_trial_keeps_the_finished_attempts(workspace, monkeypatch):
    from pipeline.confine.executor import RuleExecutor

    pids: list[int] = []

    def run(self, contexts):  # the rule processes are up: Ctrl-C now
        pids.extend(p.proc.pid for p in self.procs.values() if p.proc is not None)
        raise KeyboardInterrupt

    monkeypatch.setattr(RuleExecutor, "run", run)
    with OllamaStub(script=[BAD_IMPORT, fenced(GOOD_RULE)]) as s:
        r = invoke("generate", RULE, "--workspace", workspace, "--host", s.url, "--embedder",
                   "hashing", "--timeout", "30", "--quiet")
    line = interrupted_line(r)
    [c] = CandidateStore(workspace / "data" / "rule_candidates").list()
    assert f"1 finished attempt(s) are kept as candidate {c.id} (failed)" in line
    assert f"shift-rules review {c.id}" in line and "re-run the same command" in line
    assert len(c.attempts) == 1 and c.status == "failed"  # the record is complete, valid JSON
    assert pids, "the interrupt did not happen inside the trial"
    alive = [p for p in pids if psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE]
    assert alive == [], f"rule processes left running: {alive}"
    no_temps(workspace / "data")


def test_generate_interrupted_before_any_attempt_stores_nothing(workspace, monkeypatch):
    import pipeline.authoring.generate as gen

    def ensure_world(*a, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(gen, "ensure_world", ensure_world)
    with OllamaStub(script=fenced(GOOD_RULE)) as s:
        r = invoke("generate", RULE, "--workspace", workspace, "--host", s.url, "--embedder", "hashing")
    line = interrupted_line(r)
    assert "nothing was stored" in line and "re-run the same command" in line
    assert CandidateStore(workspace / "data" / "rule_candidates").ids() == []


def test_approve_interrupted_before_the_toml_leaves_no_approved_rule(workspace, pending, monkeypatch):
    store = CandidateStore(workspace / "data" / "rule_candidates")
    record = (store.dir(pending) / "candidate.json").read_bytes()
    assert invoke("keys", "--init").exit_code == 0  # its announcement is not part of the test
    interrupt_on_replace(monkeypatch, "on_road.toml")
    args = ["review", pending, "--approve", "--rule-id", "on_road", "--workspace", workspace]
    line = interrupted_line(invoke(*args))
    assert "--replace" in line and "re-run the same command" in line
    rules = workspace / "rules"
    assert not (rules / "on_road.toml").exists()
    with pytest.raises(RuleIntegrityError):  # the labeller does not take the bare .py as approved
        load_rules(rules, select=["on_road"])
    assert (store.dir(pending) / "candidate.json").read_bytes() == record  # still pending
    no_temps(workspace)
    monkeypatch.setattr(os, "replace", REAL_REPLACE)
    r = invoke(*args, "--replace")  # what the line says: the same command, with --replace
    assert r.exit_code == 0, r.output
    assert load_rules(rules, select=["on_road"])[0].sha256 == store.load(pending).rule["sha256"]


def test_pin_interrupted_before_the_toml_leaves_the_rule_as_it_was(workspace, monkeypatch):
    rules = workspace / "rules"
    py = rules / "drivable_area.py"
    py.write_bytes(py.read_bytes() + b"\n# reviewed by alice\n")
    before = snapshot(rules)
    assert invoke("keys", "--init").exit_code == 0
    interrupt_on_replace(monkeypatch, "drivable_area.toml")
    line = interrupted_line(invoke("pin", "drivable_area", "--reviewer", "alice", "--workspace", workspace))
    assert "as before or pinned" in line and "re-run the same command" in line
    assert snapshot(rules) == before
    no_temps(rules)
    monkeypatch.setattr(os, "replace", REAL_REPLACE)
    r = invoke("pin", "drivable_area", "--reviewer", "alice", "--workspace", workspace)
    assert r.exit_code == 0, r.output
    load_rules(rules, select=["drivable_area"])


class _HalfWriter:
    """A file that writes half of what it is given, then is interrupted."""

    def __init__(self, fh) -> None:
        self.fh = fh

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.fh.close()

    def write(self, data: bytes) -> int:
        self.fh.write(data[: len(data) // 2])
        self.fh.flush()
        raise KeyboardInterrupt


def test_keys_init_interrupted_while_writing_the_key_leaves_no_partial_key(keys_dir, monkeypatch):
    real = os.fdopen

    def fdopen(fd, *a, **kw):
        fh = real(fd, *a, **kw)
        return _HalfWriter(fh) if os.readlink(f"/proc/self/fd/{fd}").endswith("signing.key") else fh

    monkeypatch.setattr(os, "fdopen", fdopen)
    line = interrupted_line(invoke("keys", "--init"))
    assert "re-run the same command" in line
    assert not (keys_dir / "signing.key").exists(), "a half-written signing key was left"
    monkeypatch.setattr(os, "fdopen", real)
    r = invoke("keys", "--init")
    assert r.exit_code == 0, r.output
    assert "signing key" in r.output and (keys_dir / "signing.key").is_file()


def test_index_interrupted_mid_build_is_rebuilt_next_time(workspace, monkeypatch):
    from pipeline.authoring.embedders import HashingEmbedding

    real = HashingEmbedding.__call__
    calls = {"n": 0}

    def embed(self, input):
        calls["n"] += 1
        if calls["n"] == 2:  # the first batch is stored, the second is not
            raise KeyboardInterrupt
        return real(self, input)

    monkeypatch.setattr(HashingEmbedding, "__call__", embed)
    line = interrupted_line(invoke("index", "--workspace", workspace, "--embedder", "hashing"))
    assert "rebuilt on the next run" in line
    monkeypatch.setattr(HashingEmbedding, "__call__", real)
    r = invoke("index", "--workspace", workspace, "--embedder", "hashing")
    assert r.exit_code == 0, r.output
    assert "rebuilt" in r.output and "up to date" not in r.output
    r = invoke("index", "--workspace", workspace, "--embedder", "hashing")
    assert "up to date" in r.output
