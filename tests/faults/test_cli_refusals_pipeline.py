"""`shift-label` / `shift-rules` refusals an outside attacker found giving a traceback, a wrong
stream, a silent exit 0 or harmful advice: each is one `error:` line on stderr and exit 2 (or
one `interrupted:` line and 130 when a Ctrl-C is the cause)."""

from __future__ import annotations

import pickle
import shutil

import pytest

from pipeline import sigint
from pipeline.cli.label import app as label_app
from pipeline.cli.rules import app as rules_app

from .helpers import runner


def _err_line(res, code: int = 2, *needles: str) -> str:
    assert res.exit_code == code, res.output
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in res.output, res.output
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize(("host", "why"), [("bad host:xx", "Port could not be cast"),
                                           ("127.0.0.1:999999", "Port out of range")])
def test_a_malformed_host_names_the_flag(host, why, tmp_path):
    res = runner.invoke(rules_app, ["generate", "a rule", "--host", host, "-w", str(tmp_path)])
    _err_line(res, 2, "--host", why, "host[:port]")


def test_an_empty_model_names_the_flag(tmp_path):
    _err_line(runner.invoke(rules_app, ["generate", "a rule", "--model", "", "-w", str(tmp_path)]), 2, "--model is empty")


@pytest.mark.parametrize("target", ["missing.pub", "."])
def test_trusting_a_missing_key_file_names_it(target, tmp_path, monkeypatch):
    monkeypatch.setenv("SHIFT_KEYS_DIR", str(tmp_path / "keys"))
    _err_line(runner.invoke(rules_app, ["keys", "--trust", str(tmp_path / target)]), 2, "--trust", "not a file")


def test_pin_errors_go_to_stderr(tmp_path):
    res = runner.invoke(rules_app, ["pin", "nonexist", "--reviewer", "me", "-w", str(tmp_path)])
    _err_line(res, 2, "no rule file")
    assert res.stdout.strip() == ""


@pytest.mark.parametrize("kind", ["file", "missing"])
def test_a_workspace_that_is_not_a_directory_is_refused(kind, tmp_path):
    ws = tmp_path / "ws.txt"
    if kind == "file":
        ws.write_text("x")
    _err_line(runner.invoke(rules_app, ["review", "--list", "-w", str(ws)]), 2, "not a workspace directory")


def test_an_error_caused_by_a_ctrl_c_is_an_interrupt(monkeypatch, tmp_path):
    """A Ctrl-C inside an extension module's import or a library callback surfaces as that
    library's error (ImportError "initialization failed", a pydantic error): still 130."""
    import pipeline.authoring.generate as gen

    def broken(*_a, **_k):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as e:
            raise ImportError("initialization failed") from e

    monkeypatch.setattr(gen, "build_index", broken)
    res = runner.invoke(rules_app, ["index", "--embedder", "hashing", "-w", str(tmp_path)])
    _err_line(res, 130, "interrupted:")
    assert sigint.caused_by_interrupt(ValueError("x")) is False


def test_stats_on_a_folder_of_datasets_points_at_them_and_never_advises_deleting(mini_artifacts, tmp_path):
    holder = mini_artifacts.parent
    line = _err_line(runner.invoke(label_app, ["stats", "--artifacts", str(holder)]), 2, mini_artifacts.name)
    assert "delete" not in line
    line = _err_line(runner.invoke(label_app, ["stats", "--artifacts", str(tmp_path)]), 2, "not a dataset directory")
    assert "delete" not in line


def test_stats_ctrl_c_is_one_line(mini_artifacts, monkeypatch):
    import pipeline.labelling.stats as stats

    def interrupted(_ds):
        raise KeyboardInterrupt

    monkeypatch.setattr(stats, "compute_stats", interrupted)
    _err_line(runner.invoke(label_app, ["stats", "--artifacts", str(mini_artifacts)]), 130, "interrupted:")


def test_a_corrupt_table_is_one_line_without_duckdbs_sql(mini_artifacts, tmp_path):
    ds = tmp_path / mini_artifacts.name
    shutil.copytree(mini_artifacts, ds)
    (ds / "samples.parquet").write_bytes(b"garbage")
    _err_line(runner.invoke(label_app, ["stats", "--artifacts", str(ds)]), 2, "samples.parquet")


def test_build_refuses_a_published_dataset_as_out_and_huge_worker_counts(mini_world, mini_artifacts, tmp_path):
    common = ["build", "--dataroot", str(mini_world), "--version", "v1.0-mini", "--limit", "8", "--anchors-k", "4",
              "--raster", "test", "--quiet"]
    before = sorted(p.name for p in mini_artifacts.iterdir())
    _err_line(runner.invoke(label_app, [*common, "--out", str(mini_artifacts), "--workers", "0"]), 2,
              "is a published dataset directory")
    assert sorted(p.name for p in mini_artifacts.iterdir()) == before
    _err_line(runner.invoke(label_app, [*common, "--out", str(tmp_path / "o"), "--workers", "99999"]), 2,
              "--workers 99999", "at most")


def test_build_names_a_bad_anchor_pickle(mini_world, tmp_path):
    bad = tmp_path / "garb.pkl"
    bad.write_text("garbage\n")
    odd = tmp_path / "odd.pkl"
    odd.write_bytes(pickle.dumps([[1, 2], [3]]))
    for f in (bad, odd):
        res = runner.invoke(label_app, ["build", "--dataroot", str(mini_world), "--version", "v1.0-mini", "--out",
                                        str(tmp_path / "o"), "--limit", "8", "--raster", "test", "--workers", "0",
                                        "--anchors-pkl", str(f), "--quiet"])
        _err_line(res, 2, "--anchors-pkl", str(f))


def test_world_never_replaces_a_dataset_and_caps_workers(mini_artifacts, tmp_path):
    before = sorted(p.name for p in mini_artifacts.iterdir())
    _err_line(runner.invoke(label_app, ["world", "--out", str(mini_artifacts), "--force", "--quiet"]), 2,
              "not a world")
    assert sorted(p.name for p in mini_artifacts.iterdir()) == before
    _err_line(runner.invoke(label_app, ["world", "--out", str(tmp_path / "w"), "--workers", "99999999999"]), 2,
              "--workers")
    assert not (tmp_path / "w").exists()


@pytest.mark.parametrize("rules", ["", ",,"])
def test_a_rules_flag_naming_no_rule_is_refused(rules, mini_world, tmp_path):
    """`--rules ''` once built with every rule, as if the flag were absent."""
    res = runner.invoke(label_app, ["build", "--dataroot", str(mini_world), "--version", "v1.0-mini", "--out",
                                    str(tmp_path / "o"), "--rules", rules, "--quiet"])
    _err_line(res, 2, "--rules", "names no rule")
    assert not (tmp_path / "o").exists()


def test_an_empty_candidate_list_says_so_on_stderr_only(tmp_path):
    """`review --list` prints one TSV line per candidate (scripts read stdout); with none, a person
    is told on stderr instead of seeing nothing."""
    res = runner.invoke(rules_app, ["review", "--list", "-w", str(tmp_path)])
    assert res.exit_code == 0 and res.stdout == ""
    assert "no reviewable candidates" in res.stderr


def test_an_interrupt_is_found_on_either_link_of_the_chain():
    """numpy's "multiarray failed to import" is raised *from* its first ImportError while handling
    the KeyboardInterrupt: the interrupt is on the __context__ of an exception that has a __cause__."""
    first = ImportError("first")
    try:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise ImportError("numpy._core.multiarray failed to import") from first
    except ImportError as e:
        outer = e
    assert outer.__cause__ is first and isinstance(outer.__context__, KeyboardInterrupt)
    assert sigint.caused_by_interrupt(outer)
    assert not sigint.caused_by_interrupt(first)
