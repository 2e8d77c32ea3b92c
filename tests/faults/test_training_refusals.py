"""`shift-train` faults found by an independent attacker (bad input, Ctrl-C): each is one line, exit
2 (130 for Ctrl-C), no traceback, and nothing is created where it was refused.

1. Ctrl-C between start-up and the command's handler (typer's silent 130); an exception caused
   by a Ctrl-C (an ImportError "initialization failed") is "interrupted", not a traceback.
2. Huge integers (--seed, --jobs, --eval-seed, run.seed, any integer setting).
3. An empty --out / --artifacts.
4. An unknown backbone (registry-backed config values) before anything is created.
5. `evaluate --role bogus`.
6. A batch or a training set of one sample (BatchNorm); the train loader never yields a lone
   last batch of one sample.
7. A garbage RUN/config.json.
8. Disk full inside torch.save ("unexpected pos").
9. Nulls in samples.parquet, NaN in its state columns.
10. stage2/best.pt replaced by another task's checkpoint, or one of other anchors / another K.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from model.cli import app
from tests.faults.helpers import REPO, SETS, one_line, runner
from tests.fixtures.signals import sigint_default
from tests.fixtures.tiny_artifacts import write_tiny_artifacts

ENTRY = "import sys; from model.cli import app; sys.exit(app())"  # what the console script runs
ENV = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def trained(art, tmp_path_factory) -> Path:
    """A finished tiny `shift` run (stage 1 + stage 2) of ``art``, not evaluated."""
    out = tmp_path_factory.mktemp("trained") / "run"
    res = runner.invoke(app, ["run", "-a", str(art), "-o", str(out), *SETS, "--no-evaluate"])
    assert res.exit_code == 0, res.output
    return out


def _run(art: Path, out: Path, *extra: str, cmd: str = "run"):
    return runner.invoke(app, [cmd, "-a", str(art), "-o", str(out), *SETS, *extra])


# --- 1: Ctrl-C between start-up and the command's body -------------------------------------------

_SIGINT_IN_PARSING = """
import os, signal, sys
import model.cli as cli
original = cli._OneLineUsageErrors.get_command
def get_command(self, ctx, name):  # typer is resolving the command: after the imports, before its body
    os.kill(os.getpid(), signal.SIGINT)
    return original(self, ctx, name)
cli._OneLineUsageErrors.get_command = get_command
sys.exit(cli.app())
"""


def test_ctrl_c_before_the_command_body_is_one_interrupted_line(art, tmp_path):
    """A SIGINT that lands while typer parses (after the imports, before the command's own
    handler) is held and reported by the command: one line and 130, not typer's silent 130."""
    out = tmp_path / "run"
    p = subprocess.run([sys.executable, "-c", _SIGINT_IN_PARSING, "run", "-a", str(art), "-o", str(out), "-q",
                        *SETS], cwd=REPO, env=ENV, capture_output=True, text=True, timeout=120,
                       preexec_fn=sigint_default)
    assert p.returncode == 130, (p.returncode, p.stderr)
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("interrupted:"), p.stderr
    assert not out.exists()


@pytest.mark.parametrize("command", ["evaluate", "run"])
def test_ctrl_c_at_several_instants_is_one_interrupted_line(art, trained, tmp_path, command):
    for i, delay in enumerate((0.3, 0.9, 1.3, 1.6, 1.8, 2.2)):
        args = (["evaluate", str(trained), "-q", "--figures", "0", "--json"] if command == "evaluate"
                else ["run", "-a", str(art), "-o", str(tmp_path / f"r{i}"), "-q", "-m", "covernet", *SETS,
                      "--set", "stage2.epochs=100000", "--set", "stage2.patience=100000"])
        p = subprocess.Popen([sys.executable, "-c", ENTRY, *args], cwd=REPO, env=ENV, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True, preexec_fn=sigint_default)
        time.sleep(delay)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=120)
        where = (delay, p.returncode, err)
        assert "Traceback" not in err, where
        if p.returncode in (0, 2):  # finished (or refused) before the signal
            continue
        assert p.returncode == 130, where
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("interrupted:"), where


@pytest.mark.parametrize("argv", [["--help"], ["run", "--help"], ["run", "--no-such-flag"], []])
def test_help_and_usage_errors_restore_ctrl_c(argv):
    """`app()` holds SIGINT until a command's body: --help and usage errors (no body runs) must
    put Python's handler back."""
    code = ("import signal, sys; from model.cli import app\n"
            f"try:\n    app({argv!r})\nexcept SystemExit:\n    pass\n"
            "print('RESTORED' if signal.getsignal(signal.SIGINT) is signal.default_int_handler else 'HELD')")
    # SIGINT at its default in the child, so Python installs its handler there even where the
    # suite itself runs with SIGINT ignored (a background job: `... &`)
    p = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=ENV, capture_output=True, text=True, timeout=120,
                       preexec_fn=sigint_default)
    assert p.stdout.strip().splitlines()[-1] == "RESTORED", p.stdout + p.stderr


def test_an_error_caused_by_ctrl_c_is_interrupted(monkeypatch, tmp_path):
    """Ctrl-C inside an import surfaces as ImportError("initialization failed") (or a library's
    own error) whose __context__ is the KeyboardInterrupt: reported as interrupted, 130."""
    import model.evaluate

    def interrupted_import(*a, **k):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise ImportError("initialization failed")  # noqa: B904 - the chain is the point

    monkeypatch.setattr(model.evaluate, "evaluate_run", interrupted_import)
    res = runner.invoke(app, ["evaluate", str(tmp_path), "-q"])
    assert one_line(res, 130).startswith("interrupted:")

    def caused(*a, **k):
        raise ValueError("a validation error") from KeyboardInterrupt()

    monkeypatch.setattr(model.evaluate, "evaluate_run", caused)
    assert one_line(runner.invoke(app, ["evaluate", str(tmp_path), "-q"]), 130).startswith("interrupted:")


# --- 2: huge integers ---------------------------------------------------------------------------

HUGE = "99999999999999999999999"


@pytest.mark.parametrize("extra,needle", [
    (["--seed", HUGE], "--seed"),
    (["--seed", str(2**32)], "--seed"),
    (["--set", f"run.seed={2**32}"], "run.seed"),
    (["--set", f"run.threads={HUGE}"], "run.threads"),
    (["--set", f"stage2.epochs={HUGE}"], "stage2.epochs"),
])
def test_huge_integers_are_refused_before_out_exists(art, tmp_path, extra, needle):
    out = tmp_path / "run"
    one_line(_run(art, out, *extra), 2, needle)
    assert not out.exists()


def test_the_largest_seed_is_accepted(art, tmp_path):
    res = _run(art, tmp_path / "run", "--seed", str(2**32 - 1), "--print-config")
    assert res.exit_code == 0 and f"seed = {2**32 - 1}" in res.output, res.output


@pytest.mark.parametrize("extra,needle", [
    (["--jobs", "99999999999999999999"], "--jobs"),
    (["--jobs", str(4 * (os.cpu_count() or 1) + 1)], "--jobs"),
    (["--eval-seed", HUGE], "--eval-seed"),
    (["--seeds", f"0,{2**32}"], "--seeds"),
    (["--seeds", HUGE], "--seeds"),  # a count: list(range(HUGE)) would exhaust the memory
])
def test_experiment_huge_integers(art, tmp_path, extra, needle):
    out = tmp_path / "results"
    one_line(runner.invoke(app, ["experiment", "reduced", "-a", str(art), "-o", str(out), *SETS, *extra]), 2, needle)
    assert not out.exists()


@pytest.mark.parametrize("cmd", ["evaluate", "export"])
def test_evaluation_seed_upper_bound(trained, cmd):
    one_line(runner.invoke(app, [cmd, str(trained), "--seed", HUGE, "-q"]), 2, "--seed", str(2**32 - 1))


# --- 3: an empty --out / --artifacts ------------------------------------------------------------

@pytest.mark.parametrize("cmd", ["run", "stage1", "stage2"])
def test_an_empty_out_is_refused(art, tmp_path, monkeypatch, cmd):
    monkeypatch.chdir(tmp_path)  # '' would be the current directory
    model = ["-m", "covernet"] if cmd == "stage2" else []
    one_line(runner.invoke(app, [cmd, "-a", str(art), "-o", "", *SETS, *model]), 2, "--out", "current directory")
    assert list(tmp_path.iterdir()) == []


def test_an_empty_experiment_out_is_refused(art, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    one_line(runner.invoke(app, ["experiment", "full", "-a", str(art), "-o", "", *SETS]), 2, "--out")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("argv", [["run", "-a", "", "-o", "OUT"], ["experiment", "full", "-a", "", "-o", "OUT"]])
def test_an_empty_artifacts_is_refused(tmp_path, monkeypatch, argv):
    monkeypatch.chdir(tmp_path)
    one_line(runner.invoke(app, [*argv, *SETS]), 2, "--artifacts", "shift-label build")
    assert list(tmp_path.iterdir()) == []


def test_an_empty_evaluate_artifacts_is_refused(trained):
    one_line(runner.invoke(app, ["evaluate", str(trained), "-a", "", "-q"]), 2, "--artifacts")


# --- 4: registry-backed config values -----------------------------------------------------------

@pytest.mark.parametrize("override,needle", [
    ("model.backbone=bogus", "model.backbone"),
    ("eval.role=bogus", "eval.role"),
])
@pytest.mark.parametrize("cmd", ["run", "stage1"])
def test_an_unknown_backbone_is_refused_before_out_exists(art, tmp_path, override, needle, cmd):
    out = tmp_path / "run"
    msg = one_line(_run(art, out, "--set", override, cmd=cmd), 2, needle, "bogus")
    if "backbone" in needle:
        assert "resnet50" in msg and "tiny" in msg  # the registered names
    assert not out.exists()


def test_experiment_unknown_backbone(art, tmp_path):
    out = tmp_path / "results"
    one_line(runner.invoke(app, ["experiment", "full", "-a", str(art), "-o", str(out), *SETS,
                                 "--set", "model.backbone=bogus"]), 2, "model.backbone")
    assert not out.exists()


# --- 5: evaluate --role bogus -------------------------------------------------------------------

def test_evaluate_an_unknown_role(trained):
    before = sorted(p.relative_to(trained) for p in trained.rglob("*"))
    one_line(runner.invoke(app, ["evaluate", str(trained), "--role", "bogus", "-q"]), 2, "--role", "bogus", "test")
    assert sorted(p.relative_to(trained) for p in trained.rglob("*")) == before


# --- 6: one sample in a batch or in the training set --------------------------------------------

@pytest.mark.parametrize("override,needle", [
    ("stage2.batch_size=1", "stage2.batch_size"),
    ("stage1.batch_size=1", "stage1.batch_size"),
    ("data.batch_size=1", "data.batch_size"),
])
def test_a_batch_of_one_is_refused(art, tmp_path, override, needle):
    out = tmp_path / "run"
    one_line(_run(art, out, "--set", override), 2, needle, ">= 2")
    assert not out.exists()


@pytest.mark.parametrize("cmd", ["run", "stage1", "stage2"])
def test_a_training_set_of_one_is_refused(art, tmp_path, cmd):
    out = tmp_path / "run"  # art: 18 train samples; 5 % of them is one
    extra = ["-m", "covernet"] if cmd == "stage2" else []
    one_line(_run(art, out, "--set", "data.fraction=0.05", *extra, cmd=cmd), 2, "data.fraction=0.05", "1 of the 18",
             str(art))
    assert not out.exists()


def test_experiment_with_a_fraction_leaving_one_sample(tmp_path):
    small = write_tiny_artifacts(tmp_path / "small", n=10)  # 6 train samples: 10 % is one
    out = tmp_path / "results"
    one_line(runner.invoke(app, ["experiment", "reduced", "-a", str(small), "-o", str(out), "--seeds", "0,", *SETS]),
             2, "data.fraction=0.1", "1 of the 6")
    assert not out.exists()


class _Ds(list):
    pass


@pytest.mark.parametrize("world,n,bs", [(1, 10, 4), (1, 9, 4), (1, 3, 4), (1, 2, 8), (2, 5, 2), (2, 9, 4),
                                        (3, 7, 2), (2, 11, 5), (4, 17, 4)])
def test_the_train_loader_never_yields_one_sample(world, n, bs):
    from model.config import load_config
    from model.runtime import DistInfo
    from model.train import Context, train_loader

    cfg = load_config("cpu-small")
    for rank in range(world):
        ctx = Context(cfg, torch.device("cpu"), DistInfo(rank, world, rank), None, False)
        loader, sampler = train_loader(ctx, _Ds(range(n)), bs)
        sizes = [len(b) for b in loader]
        assert sizes and min(sizes) >= 2, (world, n, bs, sizes)
        per_rank = len(sampler)
        # the batches used are unchanged where the last one holds >= 2 samples: full batches only
        # once there are more samples than a batch, else the one batch of all of them
        assert sizes == ([bs] * (per_rank // bs) if per_rank > bs else [per_rank]), sizes


def test_the_train_loader_refuses_one_sample_per_process():
    from model.config import load_config
    from model.runtime import DistInfo
    from model.train import Context, TrainingError, train_loader

    ctx = Context(load_config("cpu-small"), torch.device("cpu"), DistInfo(0, 2, 0), None, False)
    with pytest.raises(TrainingError, match="at least 2"):
        train_loader(ctx, _Ds(range(2)), 4)


# --- 7: a garbage config.json -------------------------------------------------------------------

@pytest.mark.parametrize("content", [b"{bad", b"[1, 2]", b"\xff\xfe{}"])
def test_a_garbage_config_json(tmp_path, content):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_bytes(content)
    one_line(runner.invoke(app, ["evaluate", str(run), "-q"]), 2, str(run / "config.json"), "re-train")
    assert sorted(p.name for p in run.iterdir()) == ["config.json"]


# --- 8: disk full inside torch.save -------------------------------------------------------------

class _FullDisk:
    """A file whose writes fail with ENOSPC after ``room`` bytes (what a full tmpfs does)."""

    def __init__(self, f, room: int):
        self._f, self._room = f, room

    def write(self, b):
        self._room -= len(b)
        if self._room < 0:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self._f.write(b)

    def __getattr__(self, name):
        return getattr(self._f, name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._f.close()
        return False


def _full_disk_for_checkpoints(monkeypatch, room: int = 2048):
    import builtins

    import model.runtime

    real_open = builtins.open

    def fake_open(path, mode="r", *a, **k):
        f = real_open(path, mode, *a, **k)
        return _FullDisk(f, room) if ".pt." in Path(path).name else f  # only torch.save's temp files

    monkeypatch.setattr(model.runtime, "open", fake_open, raising=False)


def test_disk_full_inside_torch_save_is_a_write_error(tmp_path, monkeypatch):
    from model.runtime import WriteError, atomic_save

    target = tmp_path / "best.pt"
    atomic_save({"w": torch.ones(3)}, target)
    before = target.read_bytes()
    _full_disk_for_checkpoints(monkeypatch)
    with pytest.raises(WriteError) as e:
        atomic_save({"w": torch.zeros(100_000)}, target)
    msg = str(e.value)
    assert str(target) in msg and "no space left on device" in msg and "MiB free" in msg and "--resume" in msg, msg
    assert len(msg.splitlines()) == 1
    assert target.read_bytes() == before  # the old file is intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["best.pt"]  # no temp file left


def test_disk_full_while_training_is_one_line(art, tmp_path, monkeypatch):
    _full_disk_for_checkpoints(monkeypatch)
    msg = one_line(_run(art, tmp_path / "run", "-m", "covernet", "--no-evaluate"), 2, "could not write", ".pt",
                   "MiB free")
    assert "enforce fail" not in msg or "space" in msg


def test_a_real_full_tmpfs(art, tmp_path):
    """With a real 300 KiB tmpfs as --out (where this user may mount one)."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=300k", "tmpfs", str(mnt)],
                                           capture_output=True).returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        msg = one_line(_run(art, mnt / "run", "-m", "covernet", "--no-evaluate",
                            "--set", "model.hidden_dim=4096"), 2, "could not write", "MiB free")
        assert "Traceback" not in msg
        assert not [p for p in mnt.rglob(".*.tmp")]  # no temp file left
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)


# --- 9: nulls and NaN in samples.parquet ---------------------------------------------------------

def _damaged(art: Path, tmp_path: Path, column: str, row: int, value) -> Path:
    root = tmp_path / "damaged"
    shutil.copytree(art, root)
    path = root / "samples.parquet"
    t = pq.read_table(path)
    values = t[column].to_pylist()
    values[row] = value
    i = t.schema.get_field_index(column)
    t = t.set_column(i, t.schema.field(i), pa.array(values, type=t.schema.field(i).type))
    pq.write_table(t, path)
    return root


@pytest.mark.parametrize("column,value,needle", [
    ("x", None, "null"), ("yaw", None, "null"), ("scene_name", None, "null"), ("velocity", None, "null"),
    ("velocity", float("nan"), "NaN"), ("acceleration", float("nan"), "NaN"), ("yaw_rate", float("nan"), "NaN"),
])
def test_nulls_and_nan_in_samples_are_refused(art, tmp_path, column, value, needle):
    from model.data import read_manifest
    from model.data.errors import ArtifactInvalid
    from model.data.validate import validate_artifacts

    root = _damaged(art, tmp_path, column, 3, value)
    with pytest.raises(ArtifactInvalid) as e:
        validate_artifacts(root, read_manifest(root))
    msg = str(e.value)
    assert "samples.parquet" in msg and column in msg and "row 3" in msg and needle in msg, msg
    out = tmp_path / "run"
    one_line(_run(root, out), 2, "samples.parquet", column, "row 3")
    assert not out.exists()


# --- 10: a checkpoint of another task / anchors / K in stage2/best.pt --------------------------

def _copy_run(trained: Path, tmp_path: Path) -> Path:
    run = tmp_path / "run"
    shutil.copytree(trained, run)
    return run


def _edit_meta(path: Path, **changes) -> None:
    ck = torch.load(path, map_location="cpu", weights_only=False)
    if changes.pop("drop", False):
        ck.pop("meta")
    ck.get("meta", {}).update(changes)
    torch.save(ck, path)


def test_a_stage1_checkpoint_as_best_pt_is_refused(trained, tmp_path):
    run = _copy_run(trained, tmp_path)
    (stage1_best,) = run.glob("stage1/task*/best.pt")
    shutil.copyfile(stage1_best, run / "stage2" / "best.pt")
    one_line(runner.invoke(app, ["evaluate", str(run), "-q"]), 2, str(run / "stage2" / "best.pt"), "task",
             "posterior")
    assert not (run / "eval").exists()


@pytest.mark.parametrize("changes,needle", [
    ({"anchors_sha256": "0" * 64}, "other anchors"),
    ({"num_anchors": 99}, "K = 99"),
    ({"task": "unified-drivability+stop"}, "unified-drivability+stop"),
])
def test_a_best_pt_of_other_anchors_or_task_is_refused(trained, tmp_path, changes, needle):
    run = _copy_run(trained, tmp_path)
    _edit_meta(run / "stage2" / "best.pt", **changes)
    one_line(runner.invoke(app, ["evaluate", str(run), "-q"]), 2, str(run / "stage2" / "best.pt"), needle)


def test_a_best_pt_without_meta_is_still_accepted(trained, tmp_path):
    run = _copy_run(trained, tmp_path)
    _edit_meta(run / "stage2" / "best.pt", drop=True)
    res = runner.invoke(app, ["evaluate", str(run), "-q", "--figures", "0", "--json"])
    assert res.exit_code == 0, res.output
    assert np.isfinite(json.loads(res.stdout)["NLL"])
