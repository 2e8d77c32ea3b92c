"""A retrieval index (data/rag/chroma) that Chroma cannot read, and corpus sources that are not
UTF-8: one line naming the file and the fix, exit 2, nothing deleted behind the user's back."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from pipeline.authoring.candidates import CandidateStore
from pipeline.cli.rules import app
from tests.pipeline.authoring.conftest import RULE

REPO = Path(__file__).resolve().parents[3]


def invoke(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def run_cli(*args) -> subprocess.CompletedProcess:
    """`shift-rules ...` in a fresh process (what a user re-runs; Chroma caches stores per process)."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "pipeline.cli.rules", *map(str, args)], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=300)


def _not_utf8(db: Path) -> None:
    db.write_bytes(b"\xff\xfe\x00 not UTF-8, not SQLite " * 200)


def _truncated(db: Path) -> None:
    db.write_bytes(db.read_bytes()[:5000])


@pytest.fixture
def built_index(workspace) -> Path:
    r = invoke("index", "--workspace", workspace, "--embedder", "hashing")
    assert r.exit_code == 0 and "rebuilt" in r.output, r.output
    db = workspace / "data" / "rag" / "chroma" / "chroma.sqlite3"
    assert db.is_file()
    return db


def _one_error_line(r, db: Path) -> str:
    code = r.exit_code if hasattr(r, "exit_code") else r.returncode
    output = r.output if hasattr(r, "output") else r.stdout + r.stderr
    assert code == 2, output
    assert "Traceback" not in output, output
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    text = lines[0]
    assert f"the retrieval index {db} cannot be read" in text, text
    assert f"delete {db.parent} and re-run" in text and "rebuilt from the corpus" in text, text
    return text


def _metadata_not_utf8(db: Path) -> None:  # Chroma's Rust sysdb panics (PanicException) reading it
    import sqlite3

    con = sqlite3.connect(db)
    with con:
        con.execute("update collection_metadata set str_value=CAST(x'ff80' AS TEXT)")
    con.close()


@pytest.mark.parametrize("damage", [_not_utf8, _truncated, _metadata_not_utf8],
                         ids=["not-utf8", "truncated", "metadata-not-utf8"])
def test_unreadable_index_is_one_line_naming_the_file_and_the_fix(workspace, built_index, damage):
    damage(built_index)
    damaged = built_index.read_bytes()
    args = ("index", "--workspace", workspace, "--embedder", "hashing")
    _one_error_line(invoke(*args), built_index)  # a store this process had opened
    _one_error_line(run_cli(*args), built_index)  # a fresh process opening it
    if damage is _metadata_not_utf8:  # SQLite's change counter moves when Chroma opens it; the data stays
        import sqlite3

        con = sqlite3.connect(built_index)
        assert con.execute("select count(*) from collection_metadata where str_value=CAST(x'ff80' AS TEXT)"
                           ).fetchone()[0] > 0
        con.close()
    else:
        assert built_index.read_bytes() == damaged  # reported, not silently deleted
    shutil.rmtree(built_index.parent)  # the fix the line names
    r = run_cli(*args)
    assert r.returncode == 0 and "rebuilt" in r.stdout, r.stdout + r.stderr


def test_generate_with_an_unreadable_index_stores_nothing(workspace, built_index, stub):
    _not_utf8(built_index)
    r = invoke("generate", RULE, "--workspace", workspace, "--host", stub.url, "--embedder",
               "hashing", "--quiet")
    _one_error_line(r, built_index)
    assert stub.chat_requests == []
    assert CandidateStore(workspace / "data" / "rule_candidates").ids() == []


def test_a_map_that_is_not_utf8_is_listed_as_skipped(workspace, mini_world, tmp_path):
    world = tmp_path / "world"
    shutil.copytree(mini_world, world)
    [bad, *_] = sorted((world / "maps" / "expansion").glob("*.json"))
    bad.write_bytes(b"\xff\xfe{not utf-8")
    r = invoke("index", "--workspace", workspace, "--embedder", "hashing", "--dataroot", world)
    assert r.exit_code == 0, r.output
    assert f"skipped: {bad}: unreadable map" in " ".join(r.output.split()), r.output
    assert f"mapfacts:{bad.stem}" not in invoke("index", "--workspace", workspace, "--embedder",
                                                 "hashing", "--dataroot", world, "--query",
                                                 bad.stem, "--k", "50").output
