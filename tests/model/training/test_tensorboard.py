"""`--tensorboard`: the training curves of every stage as TensorBoard scalars, equal to metrics.json."""

import json

import pytest
from typer.testing import CliRunner

from model.cli import app
from model.curves import tag_of

from .helpers import TINY

pytest.importorskip("tensorboard")
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # noqa: E402

runner = CliRunner()
SETS = [x for s in TINY for x in ("--set", s)]


def _scalars(log_dir) -> dict[str, list[tuple[int, float]]]:
    acc = EventAccumulator(str(log_dir))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def _run(artifacts, out, *flags):
    res = runner.invoke(app, ["run", "-a", str(artifacts), "-o", str(out), "-m", "shift", "--no-evaluate",
                              *flags, *SETS])
    assert res.exit_code == 0, res.output
    return out


def test_curves_equal_metrics_json_and_change_nothing(tiny_artifacts, tmp_path):
    plain = _run(tiny_artifacts, tmp_path / "plain")
    logged = _run(tiny_artifacts, tmp_path / "logged", "--tensorboard")
    stages = sorted(p.parent for p in logged.rglob("metrics.json") if (p.parent / "done.json").exists())
    assert len(stages) == 2  # the stage-1 prior and stage 2
    for stage in stages:
        rows = json.loads((stage / "metrics.json").read_text())["epochs"]
        curves = _scalars(stage / "tensorboard")
        for column in rows[0]:
            tag = tag_of(column)
            if tag is None:
                continue
            assert [s for s, _ in curves[tag]] == [r["epoch"] for r in rows], (stage, tag)
            assert [v for _, v in curves[tag]] == pytest.approx([r[column] for r in rows], rel=1e-6, nan_ok=True), (stage, tag)
        # the logging changes no number the run computes, and not its identity
        twin = plain / stage.relative_to(logged)
        old = json.loads((twin / "metrics.json").read_text())["epochs"]
        strip = [{k: v for k, v in r.items() if k != "time_s"} for r in rows]
        assert json.dumps(strip) == json.dumps([{k: v for k, v in r.items() if k != "time_s"} for r in old])
        assert not (twin / "tensorboard").exists()
    ident = [json.loads((d / "run.json").read_text())["identity"] for d in (plain, logged)]
    assert ident[0] == ident[1]


def test_missing_package_is_one_line_before_out_exists(tiny_artifacts, tmp_path, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "tensorboard" else real(name, *a))
    out = tmp_path / "r"
    res = runner.invoke(app, ["run", "-a", str(tiny_artifacts), "-o", str(out), "--tensorboard", *SETS])
    assert res.exit_code == 2
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and "tensorboard" in lines[0] and "pip install" in lines[0], res.output
    assert not out.exists()


def test_tags():
    assert tag_of("epoch") is None
    assert tag_of("val_NLL") == "val/NLL"
    assert tag_of("train_loss") == "train/loss"
    assert tag_of("time_s") == "time/epoch_s"
