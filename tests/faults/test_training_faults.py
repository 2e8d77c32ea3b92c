"""Faults during `shift-train`: corrupt checkpoints on --resume, truncated raster shards, a full
or read-only disk, a bad --out, Ctrl-C. Each is one line (no traceback), exit 2 (130 for Ctrl-C),
and nothing half-written is left where a reader would take it as complete."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from model.cli import app
from model.config import load_config
from model.train import StopTraining, run_full
from tests.faults.helpers import REPO, SETS, one_line, runner
from tests.fixtures.signals import sigint_default
from tests.fixtures.tiny_artifacts import write_tiny_artifacts
from tests.model.training.helpers import TINY


def _stage2(art, out, *extra):
    return runner.invoke(app, ["stage2", "-a", str(art), "-o", str(out), "-m", "covernet", *SETS,
                               "--set", "stage2.epochs=3", *extra])


def _no_temps(d: Path) -> None:
    assert not list(d.rglob(".*.tmp")), list(d.rglob(".*.tmp"))


# --- corrupt / truncated checkpoints ----------------------------------------------------------

@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty", "not_a_checkpoint"])
def test_corrupt_last_checkpoint_on_resume(art, tmp_path, damage):
    cfg = load_config("cpu-small", [*TINY, f"data.artifacts={art}", "model.name=covernet", "stage2.epochs=3"])
    with pytest.raises(StopTraining):
        run_full(cfg, tmp_path / "run", stop_at=lambda d, e: e == 0)
    last = tmp_path / "run" / "stage2" / "last.pt"
    data = last.read_bytes()
    if damage == "truncate":
        last.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        last.write_bytes(b"\x00not a zip" * 100)
    elif damage == "empty":
        last.write_bytes(b"")
    else:
        torch.save({"weights": 1}, last)
    res = _stage2(art, tmp_path / "run", "--resume")
    out = one_line(res, 2, str(last), "delete", "--resume")
    assert ("corrupt or truncated" in out) if damage != "not_a_checkpoint" else ("not a checkpoint" in out)
    # the fix works: delete what it names, resume
    import shutil

    shutil.rmtree(tmp_path / "run" / "stage2")
    assert _stage2(art, tmp_path / "run", "--resume").exit_code == 0


def test_corrupt_best_checkpoint_of_a_finished_stage(art, tmp_path):
    assert _stage2(art, tmp_path / "run").exit_code == 0
    best = tmp_path / "run" / "stage2" / "best.pt"
    best.write_bytes(best.read_bytes()[:100])
    one_line(_stage2(art, tmp_path / "run", "--resume"), 2, str(best), "corrupt or truncated")
    (tmp_path / "run" / "stage2" / "done.json").write_text("{")
    one_line(_stage2(art, tmp_path / "run", "--resume"), 2, "done.json", "cannot be read")


def test_corrupt_prior_on_resume(art, tmp_path):
    args = ["run", "-a", str(art), "-o", str(tmp_path / "run"), "-m", "sngp-rules", *SETS, "--no-evaluate"]
    assert runner.invoke(app, args).exit_code == 0
    pt = tmp_path / "run" / "stage1" / "prior" / "prior.pt"
    pt.write_bytes(pt.read_bytes()[:-50])
    out = one_line(runner.invoke(app, [*args, "--resume"]), 2, "prior.pt", "delete")
    assert str(tmp_path / "run" / "stage1" / "prior") in out


# --- raster shard truncated, seen with DataLoader workers -------------------------------------

def test_truncated_raster_shard_with_loader_workers(tmp_path):
    root = write_tiny_artifacts(tmp_path / "ds", n=30)
    shard = root / "rasters" / "mini_train-00001.npy"
    shard.write_bytes(shard.read_bytes()[:-300])
    res = _stage2(root, tmp_path / "run", "--set", "data.num_workers=2")
    one_line(res, 2, str(shard), "truncated")


# --- disk full / read-only during training, wrong-type --out ----------------------------------

@pytest.mark.parametrize("fault", ["enospc", "erofs", "torch_write_failed"])
def test_a_write_failing_mid_training_leaves_the_last_complete_checkpoint(art, tmp_path, monkeypatch, fault):
    real_save = torch.save
    seen = {"last": 0}

    def failing_save(obj, f, *a, **kw):
        name = getattr(f, "name", str(f))
        if ".last.pt." in str(name):
            seen["last"] += 1
            if seen["last"] == 2:  # the second epoch's checkpoint: half written, then the disk fails
                f.write(b"PK\x03\x04 partial")
                if fault == "enospc":
                    raise OSError(errno.ENOSPC, "No space left on device")
                if fault == "erofs":
                    raise OSError(errno.EROFS, "Read-only file system")
                raise RuntimeError("[enforce fail at inline_container.cc:603] . unexpected pos 64 vs 0\n"
                                   "PytorchStreamWriter failed writing file data/0: file write failed")
        return real_save(obj, f, *a, **kw)

    monkeypatch.setattr(torch, "save", failing_save)
    run = tmp_path / "run"
    res = _stage2(art, run)
    want = {"enospc": "no space left on device", "erofs": "read-only file system",
            "torch_write_failed": "file write failed"}[fault]
    one_line(res, 2, "could not write", str(run / "stage2" / "last.pt"), want, "--resume")
    _no_temps(run)
    assert not (run / "stage2" / "done.json").exists()
    ck = torch.load(run / "stage2" / "last.pt", weights_only=False)  # the previous epoch's, intact
    assert ck["epoch"] == 0 and len(ck["history"]) == 1
    monkeypatch.setattr(torch, "save", real_save)
    assert _stage2(art, run, "--resume").exit_code == 0
    assert json.loads((run / "stage2" / "done.json").read_text())["epochs"] == 3


def test_out_is_a_file_or_below_one(art, tmp_path):
    f = tmp_path / "taken"
    f.write_text("x")
    one_line(_stage2(art, f), 2, str(f), "is not a folder")
    one_line(_stage2(art, f / "run"), 2, f"{f} is a file, not a folder")
    assert f.read_text() == "x"


def test_out_on_a_read_only_file_system(art, tmp_path, monkeypatch):
    import tempfile

    real = tempfile.mkstemp
    ro = tmp_path / "ro"

    def mkstemp(*a, dir=None, **kw):
        if dir is not None and Path(dir) == ro:
            raise OSError(errno.EROFS, "Read-only file system")
        return real(*a, dir=dir, **kw)

    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)
    one_line(_stage2(art, ro), 2, f"--out {ro} is not writable (read-only file system)")


def test_stale_temp_files_of_a_killed_write_are_removed(art, tmp_path):
    cfg = load_config("cpu-small", [*TINY, f"data.artifacts={art}", "model.name=covernet", "stage2.epochs=2"])
    with pytest.raises(StopTraining):
        run_full(cfg, tmp_path / "run", stop_at=lambda d, e: e == 0)
    stale = tmp_path / "run" / "stage2" / ".last.pt.abc123.tmp"
    stale.write_bytes(b"half")
    run_full(cfg, tmp_path / "run", resume=True)
    assert not stale.exists()


# --- Ctrl-C -----------------------------------------------------------------------------------

def test_ctrl_c_says_what_was_kept_and_how_to_resume(art, tmp_path, monkeypatch):
    import model.training.loop as loop  # the epoch loop (model.train re-exports it)

    real = loop._broadcast
    calls = {"n": 0}

    def interrupting(*a, **kw):
        calls["n"] += 1
        if calls["n"] == 2:  # after the second epoch was saved
            raise KeyboardInterrupt
        return real(*a, **kw)

    monkeypatch.setattr(loop, "_broadcast", interrupting)
    run = tmp_path / "run"
    out = one_line(_stage2(art, run), 130, "interrupted:", f"kept {run / 'stage2' / 'last.pt'} with 2 of 3 epoch(s)",
                    "--resume")
    assert "lost" in out
    monkeypatch.setattr(loop, "_broadcast", real)
    res = _stage2(art, run, "--resume")
    assert res.exit_code == 0, res.output
    hist = json.loads((run / "stage2" / "metrics.json").read_text())["epochs"]
    assert [r["epoch"] for r in hist] == [0, 1, 2]


def test_ctrl_c_before_the_first_epoch(art, tmp_path, monkeypatch):
    import model.training.loop as loop

    def interrupted(*a, **kw):
        raise KeyboardInterrupt

    monkeypatch.setattr(loop, "evaluate_task", interrupted)
    one_line(_stage2(art, tmp_path / "run"), 130, "interrupted:", "no epoch had finished", "--resume")
    _no_temps(tmp_path / "run")


def test_a_real_sigint_to_shift_train(art, tmp_path):
    """The real thing: SIGINT to a `shift-train` process in the middle of training."""
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "model.cli", "stage2", "-a", str(art), "-o", str(run), "-m", "covernet", *SETS,
           "--set", "stage2.epochs=100000", "--set", "stage2.patience=100000"]
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    # SIGINT at its default in the child, also where the suite runs with it ignored (nohup ... &)
    proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=sigint_default)
    try:
        deadline = time.monotonic() + 120
        while not (run / "stage2" / "last.pt").exists():
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "no epoch finished in 120 s"
            time.sleep(0.05)
        time.sleep(0.3)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert err.startswith("interrupted:") and "--resume" in err and "kept" in err, err
    torch.load(run / "stage2" / "last.pt", weights_only=False)  # complete
    _no_temps(run)
