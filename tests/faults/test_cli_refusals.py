"""`shift-train` refusals found by an independent tester: training over a run already in --out
without --resume, Ctrl-C while torch imports, a manifest that is not a JSON object or not UTF-8,
a bogus --device, a preset file that is not UTF-8. Each is one line (no traceback), exit 2 (130
for Ctrl-C), and nothing is written where it was refused."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from model.cli import app
from tests.faults.helpers import REPO, SETS, one_line, runner
from tests.fixtures.signals import sigint_default


def _cmd(cmd: str, art: Path, out: Path, *extra: str):
    model = ["-m", "covernet"] if cmd == "stage2" else []
    return runner.invoke(app, [cmd, "-a", str(art), "-o", str(out), *model, *SETS, *extra])


# --- F1: --out already holds a run ------------------------------------------------------------

def test_a_finished_run_is_not_retrained_without_resume(art, tmp_path):
    out = tmp_path / "run"
    assert _cmd("stage2", art, out).exit_code == 0
    best = out / "stage2" / "best.pt"
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    for extra in ([], ["-m", "sngp"]):
        msg = one_line(_cmd("stage2", art, out, *extra), 2, str(out), "finished run", "--resume", "another --out")
        assert "unfinished" not in msg
    msg = one_line(_cmd("run", art, out, "--no-evaluate"), 2, str(out), "finished run", "--resume")
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()} == before  # nothing rewritten
    assert best.exists()
    assert _cmd("stage2", art, out, "--resume").exit_code == 0  # the fix it names works


@pytest.mark.parametrize("cmd", ["stage1", "stage2", "run"])
def test_an_unfinished_run_is_not_trained_over_without_resume(art, tmp_path, cmd):
    out = tmp_path / "run"
    (out / "stage2").mkdir(parents=True)
    (out / "run.json").write_text(json.dumps({"stage": 2}))
    one_line(_cmd(cmd, art, out), 2, str(out), "unfinished", "--resume", "another --out", "delete")
    assert sorted(p.name for p in out.iterdir()) == ["run.json", "stage2"]


def test_a_finished_prior_is_not_retrained_without_resume(art, tmp_path):
    out = tmp_path / "s1"
    assert _cmd("stage1", art, out).exit_code == 0
    one_line(_cmd("stage1", art, out), 2, str(out), "finished run", "--resume")


def test_an_empty_existing_out_is_fine(art, tmp_path):
    out = tmp_path / "empty"
    out.mkdir()
    res = _cmd("stage2", art, out)
    assert res.exit_code == 0, res.output


# --- F2: Ctrl-C while the modules import -------------------------------------------------------

def test_ctrl_c_early_in_shift_train(art, tmp_path):
    """SIGINT at several instants while torch and the model import: exit 130 and one line, never
    a segfault, an abort or a traceback."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    for pair in ((0.2, 1.0), (0.5, 1.5)):  # two at a time: two cores
        procs = []
        for delay in pair:
            cmd = [sys.executable, "-m", "model.cli", "run", "-a", str(art), "-o", str(tmp_path / f"r{delay}"),
                   "-q", "-m", "covernet", *SETS, "--set", "stage2.epochs=100000", "--set", "stage2.patience=100000"]
            procs.append((delay, time.monotonic(), subprocess.Popen(
                cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                preexec_fn=sigint_default)))  # also under nohup &
        try:
            for delay, start, proc in procs:
                time.sleep(max(0.0, start + delay - time.monotonic()))
                if proc.poll() is None:
                    proc.send_signal(signal.SIGINT)
            for delay, _, proc in procs:
                _, err = proc.communicate(timeout=60)
                where = f"SIGINT at {delay} s: rc {proc.returncode}\n{err}"
                assert "Traceback" not in err and "terminate called" not in err, where
                assert sum(line.startswith("interrupted:") for line in err.splitlines()) <= 1, where
                if proc.returncode != 130:  # it had already finished or refused
                    assert proc.returncode in (0, 2), where
                else:
                    assert len(err.strip().splitlines()) == 1 and err.startswith("interrupted:"), where
        finally:
            for _, _, proc in procs:
                if proc.poll() is None:
                    proc.kill()


# --- F4: a manifest that is not a JSON object, or not UTF-8 --------------------------------------

@pytest.mark.parametrize("content", [b"[1, 2]", b'"text"', b'{"schema_version": "\xff\xfe"}'])
def test_a_manifest_that_is_not_a_json_object(tmp_path, content):
    ds = tmp_path / "ds"
    ds.mkdir()
    (ds / "manifest.json").write_bytes(content)
    out = tmp_path / "run"
    one_line(_cmd("run", ds, out), 2, str(ds / "manifest.json"), "shift-label build")
    assert not out.exists()


# --- F9: a bogus --device, a preset that is not UTF-8 ------------------------------------------

@pytest.mark.parametrize("cmd", ["stage1", "stage2", "run"])
def test_a_bogus_device(art, tmp_path, cmd):
    out = tmp_path / "run"
    one_line(_cmd(cmd, art, out, "--device", "bogus"), 2, "--device 'bogus'", "auto", "cpu", "cuda")
    assert not out.exists()


def test_a_preset_file_that_is_not_utf8(art, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_bytes(b"[stage1]\nepochs = 1 # \xff\xfe\n")
    out = tmp_path / "run"
    one_line(_cmd("run", art, out, "-p", str(bad)), 2, "bad.toml", "UTF-8")
    assert not out.exists()
