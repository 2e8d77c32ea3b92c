"""The model side reads the rule sets from the build's manifest (model.rule_sets, resolve_rules):
which rules each stage-1 task trains on, which none does, and clear errors for a paper set the
build lacks. Manifests are built here as small dicts."""

from __future__ import annotations

import pytest

from model.data import ArtifactError, resolve_rules
from model.rule_sets import RuleSetError, left_out_message, plan_stage1

SHIPPED = {"drivability": ["drivable_area"], "stop": ["pedestrian_crossing", "red_light", "right_of_way"]}


def manifest(sets: dict[str, list[str]], ds: str = "ds-test") -> dict:
    ids = sorted(r for v in sets.values() for r in v)
    set_of = {r: s for s, v in sets.items() for r in v}
    return {"dataset_id": ds, "rules": [{"id": r, "rule_set": set_of[r]} for r in ids], "rule_sets": sets}


WITH_NEW = manifest({**SHIPPED, "generated": ["keep_speed"]})


def test_shipped_rules_give_the_tasks_of_before():
    """drivability+stop, unified: one task on the four rules in set order (as before)."""
    m = manifest(SHIPPED)
    p = plan_stage1("unified", ["drivability", "stop"], m)
    assert p.task_names() == ["unified-drivability+stop"]
    assert p.groups == [["drivable_area", "pedestrian_crossing", "red_light", "right_of_way"]]
    assert p.joined == [] and p.left_out == [] and left_out_message(p, m) == ""
    c = plan_stage1("chained", ["drivability", "stop"], m)
    assert c.task_names() == ["chained0-drivability", "chained1-stop"] and c.groups == [SHIPPED["drivability"],
                                                                                         SHIPPED["stop"]]
    assert c.left_out == []


def test_the_unified_prior_covers_a_rule_of_a_new_set():
    p = plan_stage1("unified", ["drivability", "stop"], WITH_NEW)
    assert p.task_names() == ["unified-drivability+stop+generated"]
    assert p.groups == [["drivable_area", "pedestrian_crossing", "red_light", "right_of_way", "keep_speed"]]
    assert p.joined == ["keep_speed"] and p.left_out == []


@pytest.mark.parametrize("mode,sets,left", [
    ("unified", ["stop"], ["drivable_area", "keep_speed"]),  # Table IV: only stop rules
    ("unified", ["drivability"], ["keep_speed", "pedestrian_crossing", "red_light", "right_of_way"]),
    ("chained", ["drivability", "stop"], ["keep_speed"]),  # the chained prior: one task per named set
])
def test_rules_in_no_task_are_listed_loudly(mode, sets, left):
    p = plan_stage1(mode, sets, WITH_NEW)
    assert p.left_out == left and p.joined == []
    msg = left_out_message(p, WITH_NEW)
    assert msg.startswith("warning: stage 1") and "\n" not in msg and "ds-test" in msg
    assert "rules_not_in_prior" in msg and all(r in msg for r in left)
    assert "keep_speed (generated)" in msg
    assert "--set stage1.rule_sets=" + ",".join(sets) in msg  # the fix names the missing sets too
    assert "generated" in msg.rsplit("--set", 1)[1]


def test_a_paper_set_the_build_lacks_is_refused_naming_the_sets_it_has():
    only_stop = manifest({"stop": ["red_light"]}, ds="ds-stoponly")
    with pytest.raises(RuleSetError) as e:
        plan_stage1("unified", ["drivability", "stop"], only_stop)
    msg = str(e.value)
    assert "['drivability']" in msg and "the paper's rule sets" in msg and "ds-stoponly" in msg
    assert "stop (1 rule)" in msg and "--set stage1.rule_sets=stop" in msg and "\n" not in msg
    with pytest.raises(RuleSetError, match="no such rule set"):
        plan_stage1("chained", ["speed"], WITH_NEW)


def test_resolve_rules_reads_the_sets_of_the_manifest_not_a_copy():
    """A build whose stop set holds other rules than the paper's: the manifest wins."""
    m = manifest({"drivability": ["drivable_area"], "stop": ["red_light"], "generated": ["keep_speed"]})
    assert resolve_rules("stop", m) == ["red_light"]
    assert resolve_rules("generated", m) == ["keep_speed"]
    assert resolve_rules("unified", m) == ["drivable_area", "keep_speed", "red_light"]
    with pytest.raises(ArtifactError) as e:
        resolve_rules("drivability", manifest({"stop": ["red_light"]}))
    assert "one of the paper's rule sets" in str(e.value) and "rule_sets are stop" in str(e.value)
