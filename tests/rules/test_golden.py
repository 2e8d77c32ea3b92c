"""Each shipped rule on its golden scenes (data in golden/*.json, see golden_scenes.py)."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import pytest

from pipeline.rulekit.loader import DEFAULT_RULES_DIR, load_rules, run_rule
from tests.rules.golden_scenes import load_scene, scene_paths

RULES = {r.id: r for r in load_rules(DEFAULT_RULES_DIR)}
SCENES = scene_paths()


@pytest.mark.parametrize("path", SCENES, ids=[p.stem for p in SCENES])
def test_golden_scene(path):
    scene, ctx = load_scene(path)
    got = run_rule(RULES[scene["rule"]], ctx)
    expected = np.array([a["expected"] for a in scene["anchors"]])
    wrong = [f"{a['name']}: expected {a['expected']} ({a['reason']}), got {bool(g)}"
             for a, g in zip(scene["anchors"], got, strict=True) if bool(g) != a["expected"]]
    assert not wrong, f"{path.name}:\n  " + "\n  ".join(wrong)
    assert got.tolist() == expected.tolist()


def test_every_rule_has_three_golden_scenes_with_both_outcomes():
    by_rule = Counter()
    outcomes: dict[str, set] = {}
    for p in SCENES:
        s = json.loads(p.read_text())
        by_rule[s["rule"]] += 1
        outcomes.setdefault(s["rule"], set()).update(a["expected"] for a in s["anchors"])
        assert all(a["reason"] for a in s["anchors"])
    for rid in RULES:
        assert by_rule[rid] >= 3, rid
        assert outcomes[rid] == {True, False}, rid


@pytest.mark.parametrize("path", SCENES, ids=[p.stem for p in SCENES])
def test_rules_do_not_depend_on_anchor_order_or_count(path):
    """Vectorised over anchors: permuting or duplicating anchors permutes the labels."""
    from pipeline.rulekit.context import build_from_parts

    scene, ctx = load_scene(path)
    rule = RULES[scene["rule"]]
    base = run_rule(rule, ctx)
    perm = np.r_[np.arange(ctx.num_anchors)[::-1], 0]
    ctx2 = build_from_parts(ctx.location, ctx.map, ctx.agent, ctx.agents, ctx.anchors_local[perm])
    assert run_rule(rule, ctx2).tolist() == base[perm].tolist()
