"""Rule files: hash pinning, refusal messages, atomic round trip, output validation."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from pipeline.hashing import file_sha256
from pipeline.rulekit.context import build_from_parts, make_agents, make_target
from pipeline.rulekit.execute import combine, label_sample
from pipeline.rulekit.loader import (
    DEFAULT_RULES_DIR,
    RuleIntegrityError,
    RuleOutputError,
    dumps_toml,
    load_rules,
    registry,
    run_rule,
    write_rule,
)
from pipeline.rulekit.mapindex import map_index_from_geoms
from pipeline.rulekit.rule_sets import group_rule_ids

CODE = '''"""Anchors whose last point lies ahead of the agent comply."""
import numpy as np


def check(ctx):
    return ctx.anchors_local[:, -1, 1] > 0
'''

META = {
    "text": "Keep moving forward.",
    "rule_set": "stop",
    "provenance": {"source": "llm", "author": "t\u00e9st \"quoted\"", "approved_by": "reviewer",
                   "approved_at": "2025-01-02T03:04:05Z", "model": "llama3", "candidate_id": "c-1"},
}


def _ctx(k=3):
    m = map_index_from_geoms("boston-seaport", {})
    anchors = np.zeros((k, 12, 2))
    anchors[:, :, 1] = np.linspace(-1, 1, k)[:, None] * np.arange(1, 13)
    target = make_target("i", "s", "vehicle.car", [0, 0], 0.0, [2, 4.5, 1.5])
    none = make_agents([], [], np.zeros((0, 2)), np.zeros(0), np.zeros((0, 3)))
    return build_from_parts("boston-seaport", m, target, none, anchors)


def test_write_rule_round_trip(tmp_path):
    path = write_rule(tmp_path, "forward", CODE, META)
    assert path == tmp_path / "forward.py" and path.read_text() == CODE
    meta = tomllib.loads((tmp_path / "forward.toml").read_text())
    assert meta["sha256"] == file_sha256(path)
    assert meta["provenance"]["author"] == 't\u00e9st "quoted"'
    (rule,) = load_rules(tmp_path)
    assert (rule.id, rule.text, rule.rule_set) == ("forward", "Keep moving forward.", "stop")
    assert rule.provenance["candidate_id"] == "c-1" and rule.doc.startswith("Anchors whose")
    assert run_rule(rule, _ctx()).tolist() == [False, False, True]
    assert not list(tmp_path.glob(".*tmp")), "temp files left behind"


def test_tampered_rule_is_refused_with_hash_and_fix(tmp_path):
    path = write_rule(tmp_path, "forward", CODE, META)
    expected = file_sha256(path)
    path.write_text(CODE.replace("> 0", ">= 0"))
    with pytest.raises(RuleIntegrityError) as err:
        load_rules(tmp_path)
    msg = str(err.value)
    assert "forward.py" in msg and expected in msg and file_sha256(path) in msg
    assert "shift-rules review" in msg


@pytest.mark.parametrize("damage", ["missing", "corrupt", "no_provenance", "wrong_id"])
def test_bad_metadata_is_refused(tmp_path, damage):
    write_rule(tmp_path, "forward", CODE, META)
    toml = tmp_path / "forward.toml"
    if damage == "missing":
        toml.unlink()
    elif damage == "corrupt":
        toml.write_text("id = \"forward\nsha256 = ")
    elif damage == "no_provenance":
        toml.write_text("\n".join(ln for ln in toml.read_text().splitlines() if not ln.startswith(("[", "source", "author", "approved"))))
    else:
        toml.write_text(toml.read_text().replace('id = "forward"', 'id = "other"'))
    with pytest.raises(RuleIntegrityError, match="forward"):
        load_rules(tmp_path)


def test_orphan_metadata_and_unknown_selection(tmp_path):
    write_rule(tmp_path, "forward", CODE, META)
    with pytest.raises(RuleIntegrityError, match="unknown rule"):
        load_rules(tmp_path, select=["nope"])
    (tmp_path / "forward.py").unlink()
    with pytest.raises(RuleIntegrityError, match="code file is missing"):
        load_rules(tmp_path)


def test_run_rule_validates_output(tmp_path):
    bad = {
        "ints": "def check(ctx):\n    import numpy as np\n    return np.ones(ctx.num_anchors, dtype=int)\n",
        "short": "def check(ctx):\n    import numpy as np\n    return np.ones(1, dtype=bool)\n",
        "listy": "def check(ctx):\n    return [True] * ctx.num_anchors\n",
    }
    for rid, code in bad.items():
        write_rule(tmp_path, rid, code, META)
    for rule in load_rules(tmp_path):
        with pytest.raises(RuleOutputError, match=rule.id):
            run_rule(rule, _ctx())


def test_invalid_rule_id_and_meta_rejected(tmp_path):
    with pytest.raises(ValueError, match="invalid rule id"):
        write_rule(tmp_path, "../evil", CODE, META)
    with pytest.raises(ValueError):
        write_rule(tmp_path, "ok", CODE, {"text": "x", "rule_set": "stop", "provenance": {}})
    assert not list(tmp_path.iterdir())


def test_dumps_toml_parses_back():
    meta = {"id": "a", "n": 3, "flag": True, "text": "line\nbreak \\ \"q\"", "t": {"x": "y", "l": [1, 2]}}
    assert tomllib.loads(dumps_toml(meta)) == meta


def test_shipped_rules_load_with_sets_and_label():
    rules = load_rules(DEFAULT_RULES_DIR)
    ids = [r.id for r in rules]
    assert set(ids) == {"drivable_area", "red_light", "right_of_way", "pedestrian_crossing"}
    sets = group_rule_ids(rules)
    assert sets["drivability"] == ["drivable_area"]
    assert sorted(sets["stop"]) == ["pedestrian_crossing", "red_light", "right_of_way"]
    assert all(r.provenance["source"] == "shipped" and r.doc for r in rules)
    labels = label_sample(registry(rules), _ctx())
    assert set(labels) == set(ids) and all(v.shape == (3,) for v in labels.values())
    # An empty map: no drivable area, so only the standing anchor (its footprint is the current
    # box, always allowed) complies; no stop lines, crossings or agents, so stop rules pass.
    assert labels["drivable_area"].tolist() == [False, True, False]
    assert combine(labels, sets["stop"]).all()
