"""Determinism, presets, atomic output and the bad-input errors of the world generator."""

from __future__ import annotations

import filecmp
import json
import os
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipeline.cli.label import app
from pipeline.world import generate as gen
from pipeline.world.cities import build_map
from pipeline.world.presets import get_preset
from pipeline.world.tables import scene_tables
from pipeline.world.traffic import simulate_scene

runner = CliRunner()


def _scene(seed: int, name: str = "scene-0061"):
    p = get_preset("mini")
    spec = next(s for s in p.scenes if s.name == name)
    sim = simulate_scene(build_map(spec.location), gen.sim_config(p, seed, spec.name))
    return scene_tables(spec, 0, sim, p, seed)


def test_scene_is_deterministic_per_seed():
    a, b, c = _scene(0), _scene(0), _scene(1)
    assert a["tables"] == b["tables"] and a["violations"] == b["violations"]
    assert a["tables"]["sample_annotation"] != c["tables"]["sample_annotation"]


def _tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def test_output_does_not_depend_on_worker_count(tmp_path):
    a = gen.generate_world(tmp_path / "a", "mini", seed=3, workers=1, scene_limit=2)
    b = gen.generate_world(tmp_path / "b", "mini", seed=3, workers=2, scene_limit=2)
    assert a.annotations == b.annotations > 0
    files = _tree(tmp_path / "a")
    assert files == _tree(tmp_path / "b")
    differing = [
        f
        for f in files
        if f != "shift_world/world.json"
        and not filecmp.cmp(tmp_path / "a" / f, tmp_path / "b" / f, shallow=False)
    ]
    assert differing == []
    wa, wb = (json.loads((tmp_path / x / "shift_world" / "world.json").read_text()) for x in "ab")
    assert wa["config_hash"] == wb["config_hash"] and wa["counts"] == wb["counts"]


def test_presets_cover_the_prediction_splits():
    from nuscenes.utils import splits

    mini, small, full = get_preset("mini"), get_preset("small"), get_preset("full")
    assert mini.version == "v1.0-mini" and len(mini.scenes) == 10
    assert {s.split for s in small.scenes} == {"train", "train_val", "val"} and 150 <= len(
        small.scenes
    ) <= 160
    assert len(full.scenes) == len(splits.train) + len(splits.val)
    for p in (small, full):
        for s in p.scenes:
            lst = {"train": splits.train[200:], "train_val": splits.train[:200], "val": splits.val}[
                s.split
            ]
            assert s.name in lst
        assert {s.location for s in p.scenes} == {
            "boston-seaport",
            "singapore-onenorth",
            "singapore-queenstown",
            "singapore-hollandvillage",
        }


def test_interrupted_generation_leaves_nothing(tmp_path, monkeypatch):
    def boom(*a, **k):
        raise RuntimeError("interrupted")

    monkeypatch.setattr(gen, "global_tables", boom)  # fails after the scene tables are streamed
    target = tmp_path / "w"
    with pytest.raises(RuntimeError):
        gen.generate_world(target, "mini", workers=1, scene_limit=1)
    assert not target.exists()
    assert list(tmp_path.iterdir()) == []  # the partial directory is removed as well


def test_failed_regeneration_keeps_the_previous_world(tmp_path, monkeypatch):
    target = tmp_path / "w"
    gen.generate_world(target, "mini", workers=1, scene_limit=1)
    before = (target / "v1.0-mini" / "sample_annotation.json").read_bytes()

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(gen, "_write_json", boom)
    with pytest.raises(KeyboardInterrupt):
        gen.generate_world(target, "mini", seed=5, workers=1, scene_limit=1, force=True)
    assert (target / "v1.0-mini" / "sample_annotation.json").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w"]


def test_partial_directory_is_never_a_dataroot(tmp_path, monkeypatch):
    """While writing, the tables go to a hidden sibling: the target never holds a version dir."""
    target = tmp_path / "w"
    seen = {}
    real = gen.write_world

    def spy(tmp, *a, **k):
        seen["tmp"] = tmp
        out = real(tmp, *a, **k)
        seen["target_during"] = target.exists()
        return out

    monkeypatch.setattr(gen, "write_world", spy)
    gen.generate_world(target, "mini", workers=1, scene_limit=1)
    assert (
        seen["target_during"] is False
        and seen["tmp"].parent == tmp_path
        and seen["tmp"].name.startswith(".w.partial-")
    )
    assert (target / "shift_world" / "world.json").exists()


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["world"], "--out is required"),
        (["world", "--preset", "huge", "--out", "{tmp}/x"], "unknown preset 'huge'"),
        (["world", "--out", "{tmp}/file.txt"], "is a file"),
        (["world", "--out", "{tmp}/full"], "exists and is not empty"),
    ],
)
def test_bad_input_is_one_line_and_nonzero(tmp_path, args, needle):
    (tmp_path / "file.txt").write_text("x")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("keep")
    res = runner.invoke(app, [a.replace("{tmp}", str(tmp_path)) for a in args])
    assert res.exit_code != 0
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], res.output
    assert (tmp_path / "full" / "keep.txt").read_text() == "keep"


def test_cli_writes_a_world(tmp_path, monkeypatch):
    real = gen.get_preset
    monkeypatch.setattr(
        gen,
        "get_preset",
        lambda name: real(name).__class__(
            **{**real(name).__dict__, "scenes": real(name).scenes[:1]}
        ),
    )
    res = runner.invoke(
        app,
        ["world", "--preset", "mini", "--out", str(tmp_path / "w"), "--quiet", "--workers", "1"],
    )
    assert res.exit_code == 0, res.output
    assert "1 scenes" in res.output and (tmp_path / "w" / "v1.0-mini" / "scene.json").exists()
    res = runner.invoke(
        app,
        [
            "world",
            "--preset",
            "mini",
            "--out",
            str(tmp_path / "w"),
            "--quiet",
            "--force",
            "--workers",
            "1",
        ],
    )
    assert res.exit_code == 0, res.output


def _world_files(root: Path) -> dict[str, bytes]:
    return {f: (root / f).read_bytes() for f in _tree(root) if f != "shift_world/world.json"}


def test_force_restores_the_old_world_when_the_second_rename_fails(tmp_path, monkeypatch):
    """--force moves the old world aside, then renames the new one in: when that second rename
    fails, the old world is put back and nothing hidden is left beside it."""
    target = tmp_path / "w"
    gen.generate_world(target, "mini", workers=1, scene_limit=1)
    before = _world_files(target)
    real = Path.rename

    def rename(self, dst):
        if self.name.startswith(".w.partial-"):
            raise OSError(28, "No space left on device", str(dst))
        return real(self, dst)

    monkeypatch.setattr(Path, "rename", rename)
    with pytest.raises(OSError):
        gen.generate_world(target, "mini", seed=5, workers=1, scene_limit=1, force=True)
    assert _world_files(target) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w"]


def test_force_holds_ctrl_c_over_the_renames(tmp_path, monkeypatch):
    """A Ctrl-C between the two renames of --force does not stop the publish half-way: the new
    world is in place and the old one removed (a KeyboardInterrupt there used to leave --out
    missing, the old world in a hidden .old-* directory)."""
    import signal

    target = tmp_path / "w"
    gen.generate_world(target, "mini", workers=1, scene_limit=1)
    before = _world_files(target)
    real = Path.rename

    def rename(self, dst):
        out = real(self, dst)
        if Path(dst).name.startswith(".w.old-"):
            signal.raise_signal(signal.SIGINT)  # the Ctrl-C lands right after the first rename
        return out

    monkeypatch.setattr(Path, "rename", rename)
    try:
        gen.generate_world(target, "mini", seed=5, workers=1, scene_limit=1, force=True)
    except KeyboardInterrupt:  # (not re-raised: it would stop the whole test session)
        pytest.fail(f"the Ctrl-C stopped the publish half-way: {sorted(p.name for p in tmp_path.iterdir())}")
    after = _world_files(target)
    assert after.keys() == before.keys() and after != before  # seed 5: the new world
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w"]


def _dead_pid() -> int:
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_old_worlds_left_by_a_dead_run_are_restored_or_removed(tmp_path):
    """A run killed between the renames of --force left --out missing and the previous world in
    .<out>.old-<pid>-*: the next run puts it back (so it still needs --force to be replaced); one
    left beside a complete --out is removed, like a dead run's .partial-*."""
    target = tmp_path / "w"
    gen.generate_world(target, "mini", workers=1, scene_limit=1)
    before = _world_files(target)
    pid = _dead_pid()
    target.rename(tmp_path / f".w.old-{pid}-0123abcd")
    with pytest.raises(gen.WorldError, match="--force"):
        gen.generate_world(target, "mini", seed=5, workers=1, scene_limit=1)
    assert _world_files(target) == before and sorted(p.name for p in tmp_path.iterdir()) == ["w"]
    (tmp_path / f".w.old-{pid}-4567cdef").mkdir()
    (tmp_path / f".w.partial-{pid}-89abcdef").mkdir()
    (tmp_path / f".w.old-{os.getpid()}-00000000").mkdir()  # a live process's: left alone
    gen.generate_world(target, "mini", seed=5, workers=1, scene_limit=1, force=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == [f".w.old-{os.getpid()}-00000000", "w"]


def test_world_json_counts_the_samples_the_sim_config_makes(tmp_path, monkeypatch):
    """counts.samples is each scene's SimConfig.n_samples (a preset's sim may change it), not 40."""
    from dataclasses import replace

    real = gen.get_preset
    monkeypatch.setattr(gen, "get_preset", lambda name: replace(real(name), sim={**real(name).sim, "n_samples": 24}))
    s = gen.generate_world(tmp_path / "w", "mini", workers=1, scene_limit=2)
    samples = json.loads((tmp_path / "w" / "v1.0-mini" / "sample.json").read_text())
    world = json.loads((tmp_path / "w" / "shift_world" / "world.json").read_text())
    assert len(samples) == 2 * 24 == s.samples == world["counts"]["samples"]
