"""A Ctrl-C while `shift-rules generate` builds the embedded trial world leaves nothing behind:
no world, and no hidden `.mini.partial-*` directory (the generator runs in a child process that
the Ctrl-C may or may not reach)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from tests.fixtures.signals import sigint_default

CHILD = """
import sys
from pathlib import Path
from pipeline.authoring.workspace import ensure_world
try:
    ensure_world(Path(sys.argv[1]), "v1.0-mini", is_default=True)
except KeyboardInterrupt as e:
    print("interrupted:", e)
    sys.exit(130)
print("finished")
"""


def _session_start() -> None:
    sigint_default()
    os.setsid()


@pytest.mark.parametrize("who", ["group", "parent"])  # a terminal's Ctrl-C, or a kill -INT of the parent
def test_ctrl_c_during_the_trial_world_build_leaves_nothing(tmp_path, who):
    world = tmp_path / "worlds" / "mini"
    p = subprocess.Popen([sys.executable, "-c", CHILD, str(world)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, preexec_fn=_session_start)
    deadline = time.monotonic() + 60
    while not list(world.parent.glob(".mini.partial-*")) and time.monotonic() < deadline:
        assert p.poll() is None, p.communicate()
        time.sleep(0.05)
    assert list(world.parent.glob(".mini.partial-*")), "the generator never started writing"
    time.sleep(0.3)  # into the scene simulation
    if who == "group":
        os.killpg(p.pid, signal.SIGINT)
    else:
        p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 130, (out, err)
    assert out.startswith("interrupted: the embedded trial world was not finished"), out
    assert not world.exists()
    assert sorted(x.name for x in world.parent.iterdir()) == []
