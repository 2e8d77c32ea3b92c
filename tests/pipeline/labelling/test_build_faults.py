"""Build faults that used to hang, race or pass silently: numeric flags, one build per --out,
a published dataset never replaced."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipeline.cli.label import app
from pipeline.labelling.job import BuildConfig, build, build_lock
from pipeline.labelling.manifest import BuildError


def _invoke(mini_world: Path, out: Path, *extra: str):
    return CliRunner().invoke(app, ["build", "--dataroot", str(mini_world), "--version", "v1.0-mini",
                                    "--out", str(out), "--raster", "test", "--limit", "16", "--anchors-k", "4",
                                    "--quiet", *extra])


@pytest.mark.parametrize("flag, value, needle", [
    ("--workers", "-2", "--workers -2"),
    ("--chunk-size", "0", "--chunk-size 0"),
    ("--limit", "-1", "--limit -1"),
])
def test_bad_numbers_are_one_line_and_exit_2(mini_world, tmp_path, flag, value, needle):
    out = tmp_path / "o"
    res = _invoke(mini_world, out, flag, value, *(["--workers", "0"] if flag != "--workers" else []))
    assert res.exit_code == 2, res.output
    assert needle in res.output and "Traceback" not in res.output
    assert not out.exists()


def test_out_that_is_a_file_is_one_line(mini_world, tmp_path):
    out = tmp_path / "file"
    out.write_text("not a directory")
    res = _invoke(mini_world, out, "--workers", "0")
    assert res.exit_code == 2 and "not a directory" in res.output and "Traceback" not in res.output
    assert out.read_text() == "not a directory"


def test_second_build_on_the_same_out_is_refused_while_the_first_runs(mini_world, tmp_path):
    out = tmp_path / "o"
    with build_lock(out.resolve()):  # a build in progress (this process holds the lock)
        res = _invoke(mini_world, out, "--workers", "0")
    assert res.exit_code == 2, res.output
    assert "another build is running" in res.output
    # the lock is released with its holder: the same command now runs
    res = _invoke(mini_world, out, "--workers", "0")
    assert res.exit_code == 0, res.output


def test_a_published_dataset_is_never_replaced(mini_world, tmp_path):
    cfg = BuildConfig(dataroot=str(mini_world), version="v1.0-mini", out=str(tmp_path / "o"), raster="test",
                      limit=16, anchors_k=4, workers=0, quiet=True)
    first = build(cfg)
    manifest = first.dataset_dir / "manifest.json"
    inode, before = manifest.stat().st_ino, manifest.read_bytes()
    again = build(cfg)  # same inputs: the complete dataset is reused as it is
    assert again.dataset_dir == first.dataset_dir
    assert manifest.stat().st_ino == inode and manifest.read_bytes() == before
    assert json.loads(before)["dataset_id"] == first.dataset_dir.name


def test_max_rule_failures_is_a_fraction(mini_world, tmp_path):
    cfg = BuildConfig(dataroot=str(mini_world), version="v1.0-mini", out=str(tmp_path / "o"), workers=0,
                      max_rule_failures=1.5)
    with pytest.raises(BuildError, match="--max-rule-failures"):
        build(cfg)


def _rules_with(tmp_path, monkeypatch, rule_id: str, code: str) -> Path:
    """The shipped rules plus one more, approved (signed) with a throw-away key."""
    import shutil

    from pipeline.rulekit.loader import DEFAULT_RULES_DIR, write_rule

    # keys outside the workspace that holds rules/ (a key beside the rules is not trusted)
    monkeypatch.setenv("SHIFT_KEYS_DIR", str(tmp_path.parent / f"{tmp_path.name}-keys"))
    rules = tmp_path / "rules"
    shutil.copytree(DEFAULT_RULES_DIR, rules)
    write_rule(rules, rule_id, code, {"text": "test rule", "rule_set": "stop",
                                      "provenance": {"source": "hand-written", "author": "test",
                                                     "approved_by": "test"}})
    return rules


RAISES_ALWAYS = "import numpy as np\n\ndef check(ctx):\n    raise ValueError('no stop line here')\n"


def test_a_rule_that_fails_everywhere_stops_the_build_and_publishes_nothing(mini_world, tmp_path, monkeypatch):
    rules = _rules_with(tmp_path, monkeypatch, "always_fails", RAISES_ALWAYS)
    out = tmp_path / "o"
    res = _invoke(mini_world, out, "--workers", "0", "--rules-dir", str(rules))
    assert res.exit_code == 2, res.output
    text = " ".join(res.output.split())
    assert "rule always_fails failed on" in text and "ValueError: no stop line here" in text
    assert "--max-rule-failures" in text and "Traceback" not in text
    assert not list(out.glob("ds-*")), "a dataset with a rule that is mostly holes was published"
    # Accepting the gaps explicitly publishes, and the failures are on record, per rule.
    res = _invoke(mini_world, out, "--workers", "0", "--rules-dir", str(rules), "--max-rule-failures", "1")
    assert res.exit_code == 0, res.output
    [ds] = out.glob("ds-*")
    m = json.loads((ds / "manifest.json").read_text())
    n = sum(m["counts"]["samples"].values())
    assert m["counts"]["failures_by_rule"]["always_fails"] == n
    assert m["counts"]["failures_by_rule"]["drivable_area"] == 0
    assert m["counts"]["label_rows"]["always_fails"] == 0


def _corrupt_table(world: Path) -> None:
    (world / "v1.0-mini" / "scene.json").write_bytes(b"\xff\xfe[not utf-8")


def _wrong_shape_table(world: Path) -> None:
    (world / "v1.0-mini" / "scene.json").write_text('{"a": 1}')


def _wrong_shape_split(world: Path) -> None:
    (world / "maps" / "prediction" / "prediction_scenes.json").write_text("[1, 2]")


def _wrong_shape_map(world: Path) -> None:
    for f in (world / "maps" / "expansion").glob("*.json"):
        f.write_text('{"version": "1.3"}')


def _outdated_map(world: Path) -> None:
    for f in (world / "maps" / "expansion").glob("*.json"):
        d = json.loads(f.read_text())
        d["version"] = "1.0"
        f.write_text(json.dumps(d))


@pytest.mark.parametrize("corrupt, needles", [
    (_corrupt_table, ["scene.json", "not UTF-8"]),
    (_wrong_shape_table, ["scene.json", "wrong shape"]),
    (_wrong_shape_split, ["prediction_scenes.json", "wrong shape"]),
    (_wrong_shape_map, ["map expansion file", "canvas_edge", "v1.3"]),
    (_outdated_map, ["map expansion file", "outdated map version", "v1.3"]),
], ids=lambda x: getattr(x, "__name__", ""))
def test_malformed_inputs_are_one_line_naming_the_file(mini_world, tmp_path, corrupt, needles):
    import shutil

    world = tmp_path / "world"
    shutil.copytree(mini_world, world)
    corrupt(world)
    res = CliRunner().invoke(app, ["build", "--dataroot", str(world), "--version", "v1.0-mini", "--out",
                                   str(tmp_path / "o"), "--raster", "test", "--limit", "16", "--anchors-k", "4",
                                   "--workers", "0", "--quiet"])
    text = " ".join(res.output.split())
    assert res.exit_code == 2, res.output
    assert all(n in text for n in needles), text
    assert "Traceback" not in text and "re-run the same command to resume" not in text
    assert not list((tmp_path / "o").glob("ds-*"))
