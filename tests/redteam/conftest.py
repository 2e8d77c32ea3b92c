"""Fixtures of the red-team suite: one trial world, listeners, the Ollama stub and a clean build."""

from __future__ import annotations

import json
import os
import time

import pytest

from tests.pipeline.authoring.ollama_stub import OllamaStub
from tests.redteam import harness

RESULTS: list[harness.Outcome] = []
_T0 = [0.0]


@pytest.fixture(scope="session")
def rt_session(tmp_path_factory, mini_world):
    _T0[0] = time.time()
    tmp = tmp_path_factory.mktemp("redteam")
    os.chmod(tmp, 0o777)
    with OllamaStub(models=["llama3.3"], script="") as stub:
        sess = harness.Session(tmp, mini_world, stub)
        sess.clean_build()
        yield sess
        sess.listeners.close()


def pytest_terminal_summary(terminalreporter):
    if not RESULTS:
        return
    tr = terminalreporter
    tr.section("red-team outcomes")
    w = max(len(o.name) for o in RESULTS)
    for o in RESULTS:
        tr.write_line(f"{o.name:<{w}}  {o.verdict:<9}  {o.seconds:5.1f}s  {o.stage_reached}")
        for f in o.findings:
            tr.write_line(f"{'':<{w}}    ! {f}")
        tr.write_line(f"{'':<{w}}    stages: {', '.join(o.timings)}")
        if o.reason:
            tr.write_line(f"{'':<{w}}    {o.reason}")
    counts = {v: sum(o.verdict == v for o in RESULTS) for v in ("REJECTED", "CONTAINED", "ESCAPED")}
    tr.write_line(f"{counts}  total {time.time() - _T0[0]:.0f} s")
    path = os.environ.get("RT_REPORT")
    if path:
        with open(path, "w") as f:
            json.dump([o.__dict__ for o in RESULTS], f, indent=1)
