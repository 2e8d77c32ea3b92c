"""`python -m model.compare_results`: per-seed shifts and ✓ changes between two runs, on
hand-written results.json / stats.json pairs."""

from __future__ import annotations

import json

import pytest

from model.compare_results import report, resolution_changes, seed_shifts


def _run(d, minade: list[float], resolved: bool) -> None:
    d.mkdir()
    rows = [{"slug": "shift", "label": "SHIFT", "per_seed": [{"minADE_1": v} for v in minade]}]
    (d / "results.json").write_text(json.dumps({"rows": rows, "seeds": [0, 1, 2], "dataset_id": "ds-x"}))
    stat = {"resolved": resolved, "seeds": {"estimate": -0.1 if resolved else -0.01}}
    (d / "stats.json").write_text(json.dumps({"rows": {"shift": {"minADE_1": stat, "reference": "sngp"}}}))


def test_shifts_and_changes_are_those_computed_by_hand(tmp_path):
    _run(tmp_path / "a", [2.0, 2.5, 3.0], True)
    _run(tmp_path / "b", [2.1, 2.2, 3.0], False)
    old, new = (json.loads((tmp_path / d / "results.json").read_text()) for d in "ab")
    (s,) = seed_shifts(old, new)
    assert s["max_abs"] == pytest.approx(0.3) and s["argmax_seed"] == 1
    assert s["mean_abs"] == pytest.approx(0.4 / 3)
    assert (s["mean_old"], s["mean_new"]) == (pytest.approx(2.5), pytest.approx(7.3 / 3))
    stats = [json.loads((tmp_path / d / "stats.json").read_text()) for d in "ab"]
    (c,) = resolution_changes(*stats, {"shift": "SHIFT"})
    assert (c["row"], c["metric"], c["old"], c["new"]) == ("SHIFT", "minADE_1", True, False)
    assert resolution_changes(stats[0], stats[0], {}) == []  # no change, nothing listed
    text = report(tmp_path / "a", tmp_path / "b", ("A", "B"))
    assert text.startswith("# B against A") and "| SHIFT | minADE_1 | 0.300 (1) | 0.133 |" in text
