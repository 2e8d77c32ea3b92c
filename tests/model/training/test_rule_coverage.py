"""Stage 1 never drops a rule silently: the paper's unified prior trains on every rule of the
build (also a newly approved rule in the ``generated`` set), and a run whose tasks leave rules
out says so in one warning line and in run.json (``rules_not_in_prior``)."""

from __future__ import annotations

import json

import pytest

from model.config import load_config
from model.train import run_full, run_stage1
from tests.fixtures.tiny_artifacts import DEFAULT_RULES, write_tiny_artifacts

from .helpers import TINY

NEW = "keep_speed"


@pytest.fixture(scope="module")
def with_new_rule(tmp_path_factory):
    """Tiny artifacts with the four shipped rules and one newly approved rule in ``generated``."""
    root = write_tiny_artifacts(tmp_path_factory.mktemp("newrule") / "ds", rules=(*DEFAULT_RULES, NEW))
    path = root / "manifest.json"
    m = json.loads(path.read_text())
    m["rule_sets"].pop(NEW)
    m["rule_sets"]["generated"] = [NEW]
    for r in m["rules"]:
        if r["id"] == NEW:
            r["rule_set"] = "generated"
    path.write_text(json.dumps(m))
    return root


def _cfg(art, *extra):
    return load_config("cpu-small", [*TINY, f"data.artifacts={art}", "model.name=sngp-rules", *extra])


def test_the_unified_prior_trains_on_the_new_rule_too(with_new_rule, tmp_path, capsys):
    out = tmp_path / "s1"
    run_stage1(_cfg(with_new_rule), out)
    err = capsys.readouterr().err
    assert "note: the unified prior covers every rule of the build, also keep_speed" in err
    assert "warning:" not in err
    run = json.loads((out / "run.json").read_text())
    assert run["tasks"] == ["unified-drivability+stop+generated"]
    assert run["prior_rules"] == [*DEFAULT_RULES, NEW]  # the named sets' rules first, then the new one
    assert run["rules_not_in_prior"] == []
    prior = json.loads((out / "prior" / "prior.json").read_text())
    assert NEW in prior["meta"]["rules"] and prior["meta"]["rules_not_in_prior"] == []


def test_an_ablation_prior_names_the_rules_it_leaves_out(with_new_rule, tmp_path, capsys):
    """Table IV's "only stop rules": drivable_area and the new rule are in no prior; stage 1 and
    stage 2 both record it, and the log has one warning line naming them."""
    out = tmp_path / "run"
    run_full(_cfg(with_new_rule, "stage1.rule_sets=stop", "stage2.epochs=1", "eval.n_qualitative=0"), out)
    err = capsys.readouterr().err
    (line,) = [x for x in err.splitlines() if x.startswith("warning: stage 1")]
    assert "drivable_area (drivability)" in line and "keep_speed (generated)" in line
    s1 = json.loads((out / "stage1" / "run.json").read_text())
    assert s1["tasks"] == ["unified-stop"] and s1["rules_not_in_prior"] == ["drivable_area", NEW]
    assert NEW not in s1["prior_rules"]
    s2 = json.loads((out / "run.json").read_text())
    assert s2["stage"] == 2 and s2["rules_not_in_prior"] == ["drivable_area", NEW]
