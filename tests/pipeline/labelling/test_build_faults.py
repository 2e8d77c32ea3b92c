"""Build faults that used to hang, race or pass silently: numeric flags, one build per --out,
a published dataset never replaced, a disk that fills up mid-build, `world` interrupted."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipeline.cli.label import app
from pipeline.labelling.job import BuildConfig, build, build_lock, marker_of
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


def _parts(out: Path) -> dict[Path, int]:
    """{cache part: inode} of the raster shards and label parts that have their marker."""
    return {p: p.stat().st_ino for p in (out / "cache").rglob("part-*.parquet")
            if marker_of(p).exists()} | {p: p.stat().st_ino for p in (out / "cache").rglob("*.npy")
                                          if marker_of(p).exists()}


def _sixth_label_part(where: Path, n_seen: int) -> bool:
    return "rule=" in str(where) and n_seen == 6  # cache/.../labels/rule=<id>/...: mid-chunk stage


def _assembly_failures(where: Path, n_seen: int) -> bool:
    return where.parent.name.startswith(".ds-") and ".failures.parquet" in where.name  # last stage


@pytest.mark.parametrize("fails", [_sixth_label_part, _assembly_failures], ids=["label-part", "assembly"])
def test_disk_full_mid_build_is_one_line_and_resumes_to_a_clean_builds_labels(mini_world, tmp_path, monkeypatch,
                                                                             fails):
    import errno

    import pyarrow.parquet as pq

    from tests.pipeline.labelling.test_build import _labels

    real = pq.write_table
    seen: list[Path] = []

    def disk_full(table, where, *a, **kw):
        if "rule=" in str(where):
            seen.append(Path(where))
        if fails(Path(where), len(seen)):  # half of it reaches the disk, then the disk is full
            seen.append(Path(where))
            Path(where).write_bytes(b"PAR1 half a part")
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(table, where, *a, **kw)

    monkeypatch.setattr(pq, "write_table", disk_full)
    out = tmp_path / "o"
    res = _invoke(mini_world, out, "--workers", "0", "--chunk-size", "4")
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.output, res.output
    text = lines[0]
    failed = seen[-1].with_name(seen[-1].name.split(".tmp-")[0].lstrip("."))  # the file it was writing
    assert f"could not write {failed} (no space left on device; " in text, text
    assert f"free on the disk of {out.resolve()}" in text and "free some space" in text, text
    assert "re-run the same command" in text, text
    # Nothing a reader would take as complete: no dataset, no temp file, no part without its marker.
    assert not list(out.glob("ds-*")) and not list(out.glob(".ds-*"))
    assert not [p for p in out.rglob(".*") if ".tmp" in p.name], list(out.rglob(".*"))
    assert not failed.exists() and not marker_of(failed).exists()
    done = _parts(out)
    assert done, "no chunk had finished before the disk filled"
    for p in (out / "cache").rglob("part-*.parquet"):
        assert p in done, f"{p} has no marker"
        assert pq.read_metadata(p).num_rows == json.loads(marker_of(p).read_text())["rows"]

    monkeypatch.setattr(pq, "write_table", real)  # space freed: the same command resumes
    res = _invoke(mini_world, out, "--workers", "0", "--chunk-size", "4")
    assert res.exit_code == 0, res.output
    assert all(p.stat().st_ino == ino for p, ino in done.items()), "finished chunks were recomputed"
    clean = _invoke(mini_world, tmp_path / "clean", "--workers", "0", "--chunk-size", "4")
    assert clean.exit_code == 0, clean.output
    [ds] = out.glob("ds-*")
    [ref] = (tmp_path / "clean").glob("ds-*")
    assert ds.name == ref.name and _labels(ds) == _labels(ref)


@pytest.mark.parametrize("fault, code, needle", [
    (KeyboardInterrupt, 130, "interrupted: the partial world was removed"),
    (OSError(28, "No space left on device", "/x/scene.json"), 2, "could not write /x/scene.json (No space left"),
], ids=["ctrl-c", "disk-full"])
def test_world_interrupted_or_out_of_space_leaves_out_as_it_was(tmp_path, monkeypatch, fault, code, needle):
    import pipeline.world.generate as gen

    def write_world(tmp, *a, **kw):
        (tmp / "v1.0-mini").mkdir()
        (tmp / "v1.0-mini" / "scene.json").write_text("[")  # half a world
        raise fault

    monkeypatch.setattr(gen, "write_world", write_world)
    out = tmp_path / "world"
    res = CliRunner().invoke(app, ["world", "--out", str(out), "--quiet"])
    assert res.exit_code == code, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "re-run the same command" in lines[0], res.stderr
    assert "Traceback" not in res.output
    assert not out.exists() and list(tmp_path.iterdir()) == []
