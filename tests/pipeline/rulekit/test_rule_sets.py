"""The one definition of the rule sets (pipeline.rulekit.rule_sets): the known sets and their
meaning, validation of a rule's ``rule_set`` (writer and loader), the manifest grouping, and the
model package's copy of the paper's names."""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest

from pipeline.rulekit import trust
from pipeline.rulekit.loader import (
    DEFAULT_RULES_DIR,
    RuleIntegrityError,
    dumps_toml,
    load_rules,
    write_rule,
)
from pipeline.rulekit.rule_sets import (
    DRIVABILITY,
    GENERATED,
    KNOWN_RULE_SETS,
    NEW_RULE_SET,
    PAPER_RULE_SETS,
    RULE_SETS,
    STOP,
    UNIFIED,
    UnknownRuleSet,
    check_rule_set,
    group_rule_ids,
)

CODE = "import numpy as np\n\n\ndef check(ctx):\n    return ctx.all_compliant()\n"
META = {"text": "Keep moving.", "rule_set": STOP,
        "provenance": {"source": "llm", "author": "t", "approved_by": "rev"}}


@dataclass
class _R:
    id: str
    rule_set: str


def test_known_sets_and_their_meaning():
    assert KNOWN_RULE_SETS == (DRIVABILITY, STOP, GENERATED) == ("drivability", "stop", "generated")
    assert PAPER_RULE_SETS == ("drivability", "stop") and NEW_RULE_SET == GENERATED
    assert all(RULE_SETS[s] for s in KNOWN_RULE_SETS) and UNIFIED not in RULE_SETS
    assert "paper" in RULE_SETS[DRIVABILITY] and "paper" in RULE_SETS[STOP] and "unified" in RULE_SETS[GENERATED]


def test_model_package_copy_of_the_paper_sets_agrees():
    """model/ never imports pipeline/: its one copy of the names must be these, and the default
    stage-1 config, the presets and the ablation rows may only name them."""
    from model.config import Stage1Config, load_config
    from model.data.schema import PAPER_RULE_SETS as MODEL_PAPER
    from model.data.schema import UNIFIED as MODEL_UNIFIED
    from model.experiments import PROTOCOLS

    assert MODEL_PAPER == PAPER_RULE_SETS and MODEL_UNIFIED == UNIFIED
    assert Stage1Config().rule_sets == list(PAPER_RULE_SETS)
    for preset in ("cpu-small", "paper", "smoke"):
        assert set(load_config(preset).stage1.rule_sets) <= set(PAPER_RULE_SETS), preset
    named = [o.split("=", 1)[1] for p in PROTOCOLS.values() for row in p.rows for o in row.overrides
             if o.startswith("stage1.rule_sets=")]
    assert named and {s for v in named for s in v.split(",")} <= set(PAPER_RULE_SETS)


def test_check_rule_set_accepts_known_and_names_them_otherwise():
    assert check_rule_set(" stop ") == "stop" and check_rule_set(GENERATED) == GENERATED
    for bad in ("speed", "", "Stop", None, 3):
        with pytest.raises(UnknownRuleSet) as e:
            check_rule_set(bad)
        msg = str(e.value)
        assert "known rule sets are drivability, stop, generated" in msg and "\n" not in msg
    with pytest.raises(UnknownRuleSet, match="unified is every rule of a build"):
        check_rule_set("unified")


def test_grouping_puts_known_sets_first_and_keeps_rule_order():
    rules = [_R("z_new", GENERATED), _R("b", STOP), _R("x", "legacy"), _R("a", DRIVABILITY), _R("c", STOP)]
    got = group_rule_ids(rules)
    assert list(got) == ["drivability", "stop", "generated", "legacy"]
    assert got == {"drivability": ["a"], "stop": ["b", "c"], "generated": ["z_new"], "legacy": ["x"]}
    assert group_rule_ids([]) == {}


def test_grouping_of_the_shipped_rules_is_the_manifest_of_before():
    """The shipped rules come out exactly as the manifest's rule_sets always were."""
    got = group_rule_ids(load_rules(DEFAULT_RULES_DIR))
    assert got == {"drivability": ["drivable_area"], "stop": ["pedestrian_crossing", "red_light", "right_of_way"]}
    assert list(got) == ["drivability", "stop"]


def test_writer_refuses_an_unknown_set_and_writes_nothing(tmp_path: Path):
    with pytest.raises(UnknownRuleSet, match="known rule sets are drivability, stop, generated"):
        write_rule(tmp_path, "r", CODE, {**META, "rule_set": "speed"})
    assert not list(tmp_path.iterdir())
    write_rule(tmp_path, "r", CODE, {**META, "rule_set": " generated "})
    (rule,) = load_rules(tmp_path)
    assert rule.rule_set == "generated"


def sign_into_set(rules_dir: Path, rid: str, rule_set: str) -> None:
    """A rule approved (validly signed) in ``rule_set`` before sets were checked."""
    write_rule(rules_dir, rid, CODE, META)
    toml = rules_dir / f"{rid}.toml"
    meta = tomllib.loads(toml.read_text())
    meta.pop("approval")
    meta["rule_set"] = rule_set
    meta["approval"] = trust.sign_meta(meta, trust.local_signer(workspace=trust.guarded_root(rules_dir)))
    toml.write_text(dumps_toml(meta))


def test_loader_refuses_a_signed_rule_in_an_unknown_set(tmp_path: Path):
    sign_into_set(tmp_path, "old_rule", "speed")
    with pytest.raises(RuleIntegrityError) as e:
        load_rules(tmp_path)
    msg = str(e.value)
    assert "old_rule.toml" in msg and "unknown rule set 'speed'" in msg
    assert "drivability, stop, generated" in msg
    assert "shift-rules pin old_rule --reviewer NAME --rule-set SET" in msg and "\n" not in msg
