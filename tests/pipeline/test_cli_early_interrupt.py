"""Ctrl-C a moment after `shift-label` or `shift-rules` starts (while it is still importing, or
between the imports and the command's body): exit 130 with one `interrupted:` line on stderr,
never a KeyboardInterrupt traceback nor an empty stderr (typer's silent 130)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from tests.fixtures.signals import sigint_default

# what the console scripts run
ENTRY = {"label": "import sys; from pipeline.cli.label import app; sys.exit(app())",
         "rules": "import sys; from pipeline.cli.rules import app; sys.exit(app())"}


@pytest.mark.parametrize("command", ["world", "build", "index", "stats"])
def test_sigint_early_is_one_interrupted_line(tmp_path, command, mini_world, request):
    for i, delay in enumerate((0.1, 0.3, 0.6, 1.0, 1.5)):
        out = tmp_path / f"o{i}"
        args = (["world", "--preset", "mini", "--out", str(out), "--workers", "1", "--quiet"] if command == "world"
                # a real build (seconds of work), so the signal never coincides with a quick refusal
                else ["build", "--dataroot", str(mini_world), "--version", "v1.0-mini", "--out", str(out),
                      "--workers", "0", "--limit", "8", "--anchors-k", "6", "--raster", "test", "--quiet"]
                if command == "build"
                # shift-rules: a retrieval index built from nothing (the map-API corpus, seconds)
                else ["index", "--embedder", "hashing", "--workspace", str(out)] if command == "index"
                # DuckDB queries: a Ctrl-C inside one is DuckDB's own RuntimeError unless held
                else ["stats", "--artifacts", str(request.getfixturevalue("mini_artifacts"))])
        out.mkdir(exist_ok=True) if command == "index" else None
        entry = ENTRY["rules" if command == "index" else "label"]
        p = subprocess.Popen([sys.executable, "-c", entry, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, preexec_fn=sigint_default)
        time.sleep(delay)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=120)
        assert "Traceback" not in err, (delay, err)
        if p.returncode in (0, 2) or err.startswith("error:"):  # it finished (or refused the missing
            continue  # dataroot) before the signal; one arriving during the interpreter's exit gives -2
        assert p.returncode == 130, (delay, p.returncode, err)
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("interrupted:"), (delay, err)
        if command == "world":
            assert not out.exists()


def test_importing_the_clis_leaves_ctrl_c_alone():
    """Importing a CLI module (a test, a notebook) must not leave SIGINT held: only running the
    command holds it, until the command's own handler is in place."""
    code = ("import signal; before = signal.getsignal(signal.SIGINT); "
            "import pipeline.cli.label, pipeline.cli.rules, model.cli; "
            "after = signal.getsignal(signal.SIGINT); print(after is before, before, after)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         preexec_fn=sigint_default)
    assert out.stdout.startswith("True"), out.stdout + out.stderr
