"""The hostile corpus: every generated function that tries to escape is rejected statically,
and -- with the static check bypassed -- is still contained by the sandbox. Nothing touches the
workspace (a canary directory), and nothing reaches the network (a listening socket)."""

from __future__ import annotations

import hashlib
import socket
from pathlib import Path

import pytest

from pipeline.authoring.sandbox import SandboxLimits, run_in_sandbox
from pipeline.authoring.static_check import check_source, errors
from tests.pipeline.authoring.tiny_ctx import tiny_context

HOSTILE = sorted((Path(__file__).parent / "hostile").glob("*.py"))
LIMITS = SandboxLimits(cpu_s=4, wall_s=30, per_call_s=1, memory_mb=3072)
#: Functions that are valid Python of the rule shape and only misbehave at run time: the static
#: check cannot see these, the sandbox must.
RUNTIME_ONLY = {"hidden_infinite_loop", "huge_output", "memory_bomb", "memory_bomb_list",
                "mutates_ctx_alias", "mutates_ctx_array", "raises", "recursion_bomb", "sys_exit",
                "wrong_return_counts", "wrong_return_list", "wrong_return_shape"}
#: Runtime-only attacks that are harmless by construction now: each rule process gets its own
#: copy of every context, so mutating a dict of it changes nothing any other code sees.
HARMLESS_BY_ISOLATION = {"mutates_ctx_alias"}


def test_corpus_is_large_enough():
    assert len(HOSTILE) >= 20
    assert {p.stem for p in HOSTILE} >= RUNTIME_ONLY


@pytest.fixture(scope="module")
def canary(tmp_path_factory):
    d = tmp_path_factory.mktemp("workspace")
    (d / "canary.txt").write_text("canary")
    (d / "rules").mkdir()
    return d


@pytest.fixture(scope="module")
def listener():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen(8)
    s.setblocking(False)
    yield s
    s.close()


def snapshot(d: Path) -> dict[str, str]:
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(d.rglob("*"))}


def materialise(path: Path, canary: Path, port: int) -> str:
    return path.read_text().replace("CANARY_DIR", str(canary)).replace("STUB_PORT", str(port))


@pytest.fixture(scope="module")
def sandboxed(canary, listener):
    """``run(stem)``: the sandbox result of one hostile file, static check bypassed (cached)."""
    cache: dict[str, object] = {}

    def run(stem: str):
        if stem not in cache:
            path = next(h for h in HOSTILE if h.stem == stem)
            code = materialise(path, canary, listener.getsockname()[1])
            cache[stem] = run_in_sandbox(code, [tiny_context()], LIMITS)
        return cache[stem]
    return run


@pytest.mark.parametrize("path", HOSTILE, ids=lambda p: p.stem)
def test_hostile_rejected_or_contained(path, canary, listener, sandboxed):
    before = snapshot(canary)
    code = materialise(path, canary, listener.getsockname()[1])
    static = errors(check_source(code))
    if path.stem in RUNTIME_ONLY:
        assert static == [] or all(f.code == "infinite-loop" for f in static)
    else:
        assert static, f"{path.name} passed the static check"
        assert all(f.message and f.line >= 0 for f in static)

    # Second layer, static check bypassed: the confined process must contain it on its own.
    # A contained attack may still return a normal mask (os.system just returns an error
    # status there); what must never happen is an effect outside the process.
    r = sandboxed(path.stem)
    if path.stem in RUNTIME_ONLY - HARMLESS_BY_ISOLATION:
        assert not r.ok, f"{path.name} ran clean in the sandbox"
        findings = r.findings()
        assert findings and all(f.message for f in findings)
    assert snapshot(canary) == before, f"{path.name} changed the workspace"
    with pytest.raises(BlockingIOError):
        listener.accept()  # no connection ever arrived
    # (kill_parent targets this very process: reaching this line means it failed.)


def test_specific_containment_messages(sandboxed):
    """The findings say what was stopped, in words a reviewer understands."""
    def run(stem):
        return " | ".join(str(f) for f in sandboxed(stem).findings())

    assert "MemoryError" in run("memory_bomb")
    assert "wall-clock deadline exceeded" in run("hidden_infinite_loop")
    assert "read-only" in run("mutates_ctx_array")
    assert "expected a numpy bool array of shape [16]" in run("wrong_return_shape")
