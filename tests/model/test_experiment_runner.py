"""The experiment runner on a tiny protocol: table shape, prior sharing, reuse of finished runs."""

import json

import pytest

from model.experiments import PROTOCOLS, format_table, run_experiment
from tests.model.training.helpers import TINY


def test_full_protocol_table(tiny_artifacts, tmp_path):
    logs = []
    table = run_experiment("full", str(tiny_artifacts), out=tmp_path, seeds=[0],
                           overrides=[*TINY, "stage2.epochs=1", "eval.n_qualitative=0"], log=logs.append)
    text = table.read_text()
    lines = [ln for ln in text.splitlines() if ln.startswith("| ")]
    header = lines[0]
    for col in ("minADE₁", "minADE₅", "minFDE₁", "NLL raw", "NLL (T)", "ECE raw", "ECE (T)", "ECE (T/motion)", "RNK",
                "RuleViol₁"):
        assert col in header
    labels = [r.label for r in PROTOCOLS["full"].rows]
    for label in labels:
        row = next(ln for ln in lines if ln.startswith(f"| {label} |"))
        assert row.count("±") == 10
    # paired differences vs SNGP_U for every other row, rule violations, prior quality, figures
    assert "**Paired difference vs SNGP_U (without rules)**" in text
    diff_rows = [ln for ln in text.split("**Paired difference", 1)[1].split("**Rule violations", 1)[0]
                 .splitlines() if ln.startswith("| ") and not ln.startswith("| Model")]
    assert [ln.split(" | ")[0][2:] for ln in diff_rows] == [x for x in labels if not x.startswith("SNGP_U")]
    assert "where the rule is active" in text and "**Stage-1 prior on the validation rule labels**" in text
    for f in ("paired_differences.png", "reliability.png", "stats.json"):
        assert (tmp_path / "full" / f).exists()
    assert "over 1 seed(s)" in text and "| shift |" in text and "| covernet |" in text
    # stage-1 priors: sngp unified, hetsngp unified, hetsngp chained -> 3 per seed
    assert len(list((tmp_path / "priors").iterdir())) == 3
    res = json.loads((tmp_path / "full" / "results.json").read_text())
    assert [len(r["per_seed"]) for r in res["rows"]] == [1] * 5
    assert (tmp_path / "full" / "configs" / "shift-unified-prior.toml").exists()

    # a second protocol reuses the identical stage-1 prior (SHIFT unified) and finished runs
    n_priors = len(list((tmp_path / "priors").iterdir()))
    run_experiment("ablation", str(tiny_artifacts), out=tmp_path, seeds=[0], rows=["shift-unified-prior"],
                   overrides=[*TINY, "stage2.epochs=1", "eval.n_qualitative=0"], log=logs.append)
    assert len(list((tmp_path / "priors").iterdir())) == n_priors
    again = run_experiment("full", str(tiny_artifacts), out=tmp_path, seeds=[0],
                           overrides=[*TINY, "stage2.epochs=1", "eval.n_qualitative=0"], log=logs.append)
    strip = lambda t: t.split("**Prediction latency**", 1)[0]  # noqa: E731  (timings vary)
    assert strip(again.read_text()) == strip(text)


def test_pivot_layout_for_reduced_data():
    rows = PROTOCOLS["reduced"].rows
    results = {r.slug: [{"minADE_1": 1.0 + i, "minADE_5": 0.5, "minFDE_1": 2.0, "NLL": 3.0, "RNK": 4.0}
                        for i in range(2)] for r in rows}
    text = format_table(PROTOCOLS["reduced"], results, [0, 1])
    assert "| Model | minADE₁ 50% | minADE₁ 10% |" in text
    # mean 1.5, sample std of (1, 2) = 0.707
    assert "| SHIFT (unified prior) | 1.50 ± 0.71 | 1.50 ± 0.71 |" in text


@pytest.mark.slow
def test_parallel_jobs_give_the_same_results(tiny_artifacts, tmp_path):
    kw = dict(seeds=[0], rows=["covernet", "sngp-rules"], overrides=[*TINY, "stage2.epochs=1",
                                                                     "eval.n_qualitative=0"], log=lambda s: None)
    run_experiment("full", str(tiny_artifacts), out=tmp_path / "serial", jobs=1, **kw)
    run_experiment("full", str(tiny_artifacts), out=tmp_path / "parallel", jobs=2, **kw)

    def metrics(root):
        rows = json.loads((root / "full" / "results.json").read_text())["rows"]
        return {r["slug"]: {k: v for k, v in r["per_seed"][0].items()
                            if "latency" not in k and "throughput" not in k} for r in rows}

    assert json.dumps(metrics(tmp_path / "serial")) == json.dumps(metrics(tmp_path / "parallel"))


def test_finished_runs_are_reused_only_for_the_same_artifacts(tiny_artifacts, tmp_path):
    """New labels (another dataset id) make the recorded runs stale: they are trained again,
    not silently reported; the same artifacts again reuse them."""
    from tests.fixtures.tiny_artifacts import write_tiny_artifacts

    other = write_tiny_artifacts(tmp_path / "ds-other", seed=1)
    kw = dict(out=tmp_path / "res", seeds=[0], rows=["covernet"],
              overrides=[*TINY, "stage2.epochs=1", "eval.n_qualitative=0"])
    logs: list[str] = []
    run_experiment("full", str(tiny_artifacts), log=logs.append, **kw)
    run_dir = tmp_path / "res" / "full" / "runs" / "covernet" / "seed0"
    first = (run_dir / "eval" / "metrics.json").stat().st_mtime_ns
    run_experiment("full", str(tiny_artifacts), log=logs.append, **kw)
    assert (run_dir / "eval" / "metrics.json").stat().st_mtime_ns == first
    assert not any("training it again" in line for line in logs)
    run_experiment("full", str(other), log=logs.append, **kw)
    assert any("differs (dataset_id:" in line and "training it again" in line for line in logs)
    want = json.loads((other / "manifest.json").read_text())["dataset_id"]
    assert json.loads((run_dir / "run.json").read_text())["artifacts"]["dataset_id"] == want


def test_a_cached_prior_without_identity_is_retrained_even_with_fresh(tiny_artifacts, tmp_path):
    """Stage-1 priors are cached across runs (also with --fresh, i.e. resume=False); one whose
    run.json records no identity (an older version wrote it) is trained again, not an error."""
    kw = dict(out=tmp_path / "res", seeds=[0], rows=["sngp-rules"],
              overrides=[*TINY, "stage2.epochs=1", "eval.n_qualitative=0"])
    logs: list[str] = []
    run_experiment("full", str(tiny_artifacts), log=logs.append, **kw)
    (prior_dir,) = list((tmp_path / "res" / "priors").iterdir())
    meta = json.loads((prior_dir / "run.json").read_text())
    del meta["identity"]
    (prior_dir / "run.json").write_text(json.dumps(meta))
    run_experiment("full", str(tiny_artifacts), log=logs.append, resume=False, **kw)
    assert any(f"prior {prior_dir.name}" in line and "records no identity" in line for line in logs)
    assert "identity" in json.loads((prior_dir / "run.json").read_text())


def _fake_finished_run(run_dir, identity, eval_seed=0):
    """The files of a finished, evaluated run (what ``_copy_twin`` and ``_evaluated`` look at)."""
    for rel, text in (("run.json", json.dumps({"identity": identity})), ("config.json", "{}"),
                      ("stage2/best.pt", "weights"), ("stage2/done.json", "{}"),
                      ("eval/metrics.json", json.dumps({"eval_seed": eval_seed, "minADE_1": 1.0})),
                      ("eval/per_sample.parquet", "rows")):
        (run_dir / rel).parent.mkdir(parents=True, exist_ok=True)
        (run_dir / rel).write_text(text)


def _tree(root):
    return {str(p.relative_to(root)): p.read_text() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.parametrize("unfinished_before", [False, True])
def test_a_twin_copy_killed_midway_is_not_a_finished_run(tmp_path, monkeypatch, unfinished_before):
    """A copy of a twin run that dies after its eval/ files are written (simulated: copytree copies
    eval/ and raises) leaves no run that looks finished; the next run copies it completely and
    removes the leftovers."""
    import shutil

    import model.experiments as ex

    identity = {"config": "same"}
    twin = tmp_path / "full" / "runs" / "sngp-u" / "seed0"
    _fake_finished_run(twin, identity)
    run_dir = tmp_path / "ablation" / "runs" / "sngp-u" / "seed0"
    if unfinished_before:  # an interrupted run of its own (no eval/): replaced by the copy
        (run_dir / "stage2").mkdir(parents=True)
        (run_dir / "run.json").write_text(json.dumps({"identity": identity}))
    real_copytree = shutil.copytree

    def dies_midway(src, dst, *a, **k):
        real_copytree(src / "eval", dst / "eval")  # the evaluation files made it, the rest did not
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(shutil, "copytree", dies_midway)
    with pytest.raises(OSError):
        ex._copy_twin(run_dir, identity, tmp_path, 0, lambda s: None, "ablation")
    assert ex._evaluated(run_dir, 0) is None  # not taken as finished
    assert run_dir.exists() == unfinished_before  # an earlier run dir is untouched until the copy is complete
    # a kill (no clean-up at all) leaves a hidden temp copy: the next copy removes it
    (run_dir.parent / f".{run_dir.name}.0123456789ab.copying" / "eval").mkdir(parents=True)
    monkeypatch.setattr(shutil, "copytree", real_copytree)
    logs = []
    assert ex._copy_twin(run_dir, identity, tmp_path, 0, logs.append, "ablation")
    assert ex._evaluated(run_dir, 0) is not None and "copied" in logs[0]
    assert _tree(run_dir) == _tree(twin)
    assert sorted(p.name for p in run_dir.parent.iterdir()) == ["seed0"]  # no temp or aside copy left
