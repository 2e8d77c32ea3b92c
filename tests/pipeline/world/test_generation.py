"""Determinism, presets, atomic output and the bad-input errors of the world generator."""

from __future__ import annotations

import filecmp
import json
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
