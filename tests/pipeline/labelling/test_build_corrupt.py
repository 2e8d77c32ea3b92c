"""A re-run over a corrupt file of an earlier build (or a table record missing a field) is one
`error:` line naming the file and the fix, exit 2, never a traceback."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipeline.cli.label import app


def _invoke(world: Path, out: Path):
    return CliRunner().invoke(app, ["build", "--dataroot", str(world), "--version", "v1.0-mini",
                                    "--out", str(out), "--raster", "test", "--limit", "16", "--anchors-k", "4",
                                    "--workers", "0", "--quiet"])


def _one_error_line(res) -> str:
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:"), res.output
    return lines[0]


def test_corrupt_files_of_an_earlier_build_are_one_line_naming_them(mini_world, tmp_path):
    out = tmp_path / "o"
    assert _invoke(mini_world, out).exit_code == 0
    (base,) = (out / "cache").glob("base-*")
    (ds,) = out.glob("ds-*")
    targets = [ds / "manifest.json", base / "base.json", base / "samples.parquet", base / "anchors.json",
               base / "anchors.npy", base / "sample_failures.parquet"]
    for path in targets:
        good = path.read_bytes()
        with open(path, "r+b") as fh:  # in place: the hard-linked published copy is truncated too
            fh.truncate(len(good) // 2)
        line = _one_error_line(_invoke(mini_world, out))
        assert path.name in line and "delete" in line and "re-run" in line, line
        if path.parent == base:  # published copies are hard links: both dirs must go
            assert str(base) in line and str(ds) in line, line
        else:
            assert str(ds) in line, line
        with open(path, "r+b") as fh:
            fh.write(good)
    assert _invoke(mini_world, out).exit_code == 0  # restored: the build is whole again
    # the fix the line gives works
    (base / "samples.parquet").write_bytes(b"garbage")  # breaks the link, only the cache copy
    line = _one_error_line(_invoke(mini_world, out))
    shutil.rmtree(base)
    shutil.rmtree(ds)
    assert _invoke(mini_world, out).exit_code == 0


def test_a_manifest_that_is_not_a_dataset_manifest_is_one_line(mini_world, tmp_path):
    out = tmp_path / "o"
    assert _invoke(mini_world, out).exit_code == 0
    (ds,) = out.glob("ds-*")
    (ds / "manifest.json").write_text("[1, 2]")
    line = _one_error_line(_invoke(mini_world, out))
    assert "manifest.json" in line and str(ds) in line


@pytest.mark.parametrize("table, field", [("scene", "first_sample_token"), ("log", "location"),
                                          ("sample", "scene_token"), ("instance", "category_token")])
def test_a_table_record_missing_a_field_is_one_line(mini_world, tmp_path, table, field):
    world = tmp_path / "w"
    shutil.copytree(mini_world, world, symlinks=True)
    path = world / "v1.0-mini" / f"{table}.json"
    recs = json.loads(path.read_text())
    del recs[0][field]
    path.write_text(json.dumps(recs))
    line = _one_error_line(_invoke(world, tmp_path / "o"))
    assert f"{table}.json" in line and field in line, line


@pytest.mark.parametrize("manifest", ["[1, 2]", "{not json", '{"schema_version": 999}'])
def test_stats_of_a_manifest_that_is_not_one_is_one_line(tmp_path, manifest):
    ds = tmp_path / "ds-x"
    ds.mkdir()
    (ds / "manifest.json").write_text(manifest)
    line = _one_error_line(CliRunner().invoke(app, ["stats", "--artifacts", str(ds)]))
    assert str(ds) in line


def test_the_interrupted_line_of_a_build_is_one_line_at_80_columns(tmp_path, monkeypatch):
    import pipeline.labelling.job as job

    def interrupted(cfg):
        raise KeyboardInterrupt

    monkeypatch.setattr(job, "build", interrupted)
    out = tmp_path / ("a-rather-long-output-directory-name" * 2)
    res = CliRunner().invoke(app, ["build", "--dataroot", str(tmp_path), "--out", str(out), "--quiet"],
                             env={"COLUMNS": "80"})
    assert res.exit_code == 130
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("interrupted:") and str(out) in lines[0], res.output


def test_a_short_npy_write_is_reported_as_a_full_disk(tmp_path, monkeypatch):
    import errno

    import numpy as np

    import pipeline.labelling.job as job
    from pipeline.labelling.manifest import is_write_error

    def short_write(fh, arr):
        raise OSError("12288 requested and 8064 written")  # what numpy raises when the disk fills

    monkeypatch.setattr(np, "save", short_write)
    with pytest.raises(OSError) as info:
        job._write_npy_atomic(np.zeros((4, 4)), tmp_path / "r.npy")
    assert info.value.errno == errno.ENOSPC and is_write_error(info.value)
    assert list(tmp_path.iterdir()) == []  # the temp file is gone
