"""The calibration breakdown (model/calibration_breakdown.py): hand-computed strata, bins and
contributions; the identity of its "all" ECE with the main ECE; the experiment table (with and
without the section); identical breakdowns from two evaluations of one tiny checkpoint."""

import json
import math

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from model.calibration_breakdown import (
    breakdown_lines,
    breakdown_summary,
    calibration_breakdown,
    velocities,
)
from model.experiments import Protocol, Row, format_table, row_metrics
from model.stats import ece

from .training.helpers import TINY

F32 = 1e-6  # the confidences are float32


def _hand_columns() -> dict[str, np.ndarray]:
    """10 samples. Standstill (|v| < 0.5, incl. -0.2 and 0.49): conf 0.75, 3 of 4 correct, i.e.
    perfectly calibrated. Moving (v >= 0.5, incl. exactly 0.5): conf 0.9 with 2 of 4 correct
    (over-confident by 0.4) and one conf = 1.0 wrong (the last bin). Unknown (NaN): conf 0.75,
    correct. Cities: standstill + unknown in boston, moving in singapore.

    After T (``conf``): the four 0.9 become 0.5 (calibrated, bin 7) and the 1.0 becomes 0.4, which
    is the edge 6/15 and so lies in bin 5, (1/3, 0.4]."""
    conf_raw = np.array([.75] * 4 + [.9] * 4 + [1.0, .75], dtype=np.float32)
    conf = np.array([.75] * 4 + [.5] * 4 + [.4, .75], dtype=np.float32)
    return {"conf_raw": conf_raw, "conf": conf,
            "correct": np.array([1, 1, 1, 0, 1, 1, 0, 0, 0, 1], dtype=np.float64),
            "city": np.array(["boston"] * 4 + ["singapore"] * 5 + ["boston"], dtype=object),
            "velocity": np.array([0, .3, .49, -.2, .5, 3, 10, 7, 2, np.nan], dtype=np.float32)}


def test_strata_by_hand():
    b = calibration_breakdown(_hand_columns(), temperature=1.7)
    raw = b["raw"]["strata"]
    assert {s: raw[s]["n"] for s in raw} == {"all": 10, "standstill": 4, "moving": 5, "unknown": 1,
                                             "boston": 5, "singapore": 5}
    assert raw["standstill"]["ECE"] == 0.0 and raw["standstill"]["gap"] == 0.0
    # moving: bin 13 (4 x (0.5 - 0.9)) and bin 14 (0 - 1.0): (1.6 + 1.0) / 5
    assert raw["moving"]["ECE"] == pytest.approx(0.52, abs=F32)
    assert raw["moving"]["confidence"] == pytest.approx(0.92, abs=F32) and raw["moving"]["accuracy"] == 0.4
    assert raw["moving"]["gap"] == pytest.approx(+0.52, abs=F32)  # over-confident: positive
    assert raw["unknown"]["ECE"] == 0.25 and raw["unknown"]["gap"] == -0.25  # under-confident: negative
    # all: bin 11 holds standstill (gap 0) and unknown (+0.25): (0.25 + 1.6 + 1.0) / 10
    assert raw["all"]["ECE"] == pytest.approx(0.285, abs=F32)
    assert raw["all"]["gap"] == pytest.approx(0.835 - 0.6, abs=F32)
    assert raw["boston"]["ECE"] == pytest.approx(0.25 / 5) and raw["singapore"]["ECE"] == raw["moving"]["ECE"]
    assert raw["moving"]["weighted_ece"] == pytest.approx(2.6 / 10, abs=F32)
    assert raw["unknown"]["weighted_ece"] == pytest.approx(0.025)
    cal = b["calibrated"]["strata"]
    assert cal["moving"]["ECE"] == pytest.approx(0.4 / 5, abs=F32)  # only the former p = 1 sample
    assert cal["standstill"] == raw["standstill"]
    assert b["posthoc_temperature"] == 1.7 and b["standstill_speed"] == 0.5
    assert b["partitions"] == {"motion": ["standstill", "moving", "unknown"], "city": ["boston", "singapore"]}


def test_bin_table_by_hand_edges_and_p_one():
    b = calibration_breakdown(_hand_columns())
    raw = {i: x for i, x in enumerate(b["raw"]["bins"]) if x["count"]}
    assert {i: x["count"] for i, x in raw.items()} == {11: 5, 13: 4, 14: 1}  # p = 1.0 in the last bin
    assert raw[11]["lo"] == pytest.approx(11 / 15) and raw[11]["hi"] == pytest.approx(12 / 15)
    assert raw[11]["confidence"] == 0.75 and raw[11]["accuracy"] == 0.8
    assert raw[14]["confidence"] == 1.0 and raw[14]["accuracy"] == 0.0 and raw[14]["hi"] == 1.0
    assert sum(x["count"] for x in b["raw"]["bins"]) == 10 and len(b["raw"]["bins"]) == 15
    empty = b["raw"]["bins"][0]
    assert empty["count"] == 0 and math.isnan(empty["confidence"]) and math.isnan(empty["accuracy"])
    cal = {i: x["count"] for i, x in enumerate(b["calibrated"]["bins"]) if x["count"]}
    assert cal == {5: 1, 7: 4, 11: 5}  # 0.4 = 6/15 is an edge: the lower bin, (1/3, 0.4]


def test_contributions_cancel_within_a_bin():
    """Two cities in one bin (conf 0.6, the edge 9/15, bin 8) with opposite gaps: A's samples are
    both right (acc - conf = +0.4 each), B's both wrong (-0.6 each). Bin sum -0.4, N = 4.

    ECE = 0.1; ECE_A = 0.4, ECE_B = 0.6; weighted_ece (n_s/N ECE_s) = 0.2 and 0.3, summing to
    0.5 > 0.1 (the error cancels between the cities); ece_attribution = sign(-0.4) * (+0.8, -1.2)
    / 4 = -0.2 and +0.3, summing exactly to the ECE."""
    cols = {"conf_raw": np.full(4, 0.6, dtype=np.float32), "correct": np.array([1.0, 1.0, 0.0, 0.0]),
            "city": np.array(["a", "a", "b", "b"], dtype=object), "velocity": np.full(4, 5.0, dtype=np.float32)}
    cols["conf"] = cols["conf_raw"]
    s = calibration_breakdown(cols)["raw"]["strata"]
    assert s["all"]["ECE"] == pytest.approx(0.1, abs=F32)
    assert (s["a"]["ECE"], s["b"]["ECE"]) == (pytest.approx(0.4, abs=F32), pytest.approx(0.6, abs=F32))
    assert (s["a"]["weighted_ece"], s["b"]["weighted_ece"]) == (pytest.approx(0.2, abs=F32), pytest.approx(0.3, abs=F32))
    assert (s["a"]["ece_attribution"], s["b"]["ece_attribution"]) == (pytest.approx(-0.2, abs=F32),
                                                                      pytest.approx(0.3, abs=F32))
    assert [i for i, x in enumerate(calibration_breakdown(cols)["raw"]["bins"]) if x["count"]] == [8]
    # one partition of the same samples by motion: all moving, the same as "all"
    assert s["moving"]["ece_attribution"] == pytest.approx(s["all"]["ECE"]) and s["standstill"]["n"] == 0


def test_partitions_add_up_on_random_data():
    """Over each partition: counts add to N, the attributions add to the ECE exactly, the
    count-weighted ECEs add to at least the ECE; "all" is the main ECE (model.stats.ece, the
    per-sample route of MetricSuite's value)."""
    rng = np.random.default_rng(0)
    n = 500
    conf = rng.uniform(0.05, 1.0, n).astype(np.float32)
    conf[:20] = np.float32(1.0)
    conf[20:40] = np.float32(0.6)  # on an edge
    v = rng.choice([0.0, 0.2, 0.5, 3.0, np.nan], n).astype(np.float32)
    cols = {"conf_raw": conf, "conf": np.sqrt(conf).astype(np.float32), "correct": (rng.random(n) < 0.6).astype(float),
            "city": rng.choice(["boston", "singapore"], n).astype(object), "velocity": v}
    b = calibration_breakdown(cols)
    for which, key in (("raw", "conf_raw"), ("calibrated", "conf")):
        s = b[which]["strata"]
        assert s["all"]["ECE"] == pytest.approx(ece(cols, key), rel=1e-12)
        for part in b["partitions"].values():
            assert sum(s[p]["n"] for p in part) == n
            assert sum(s[p]["ece_attribution"] for p in part) == pytest.approx(s["all"]["ECE"], rel=1e-12)
            assert sum(s[p]["weighted_ece"] for p in part) >= s["all"]["ECE"] - 1e-12
            for p in part:
                assert s[p]["weighted_ece"] == pytest.approx(s[p]["n"] / n * s[p]["ECE"], rel=1e-12)
    assert b["raw"]["strata"]["unknown"]["n"] == int(np.isnan(v).sum())
    assert b["raw"]["strata"]["standstill"]["n"] == int(np.isin(v, [0.0, np.float32(0.2)]).sum())


def test_velocities_reads_the_nan_mask(tmp_path):
    """samples.parquet stores 0.0 for an unknown velocity; state_nan_mask bit 0 makes it NaN."""
    pq.write_table(pa.table({"sample_idx": pa.array([2, 0, 1], pa.int32()),
                             "velocity": pa.array([0.0, 0.0, 4.0], pa.float32()),
                             "state_nan_mask": pa.array([1, 0, 6], pa.int8())}), tmp_path / "samples.parquet")
    got = velocities(tmp_path, np.array([0, 1, 2]))
    assert got[0] == 0.0 and got[1] == 4.0 and np.isnan(got[2])


def _results_with(cols: dict[str, np.ndarray]) -> dict:
    return {"ref": [{"ECE": 0.0, "calibration": calibration_breakdown(cols)}] * 2, "b": [{"ECE": 0.0}]}


def test_table_renders_the_breakdown_and_skips_old_runs():
    proto = Protocol("t", "T", (Row("", "Ref", "sngp"), Row("", "B", "shift")))
    text = "\n".join(breakdown_lines(proto.rows, _results_with(_hand_columns())))
    head = next(ln for ln in text.splitlines() if ln.startswith("| Model"))
    assert head == "| Model | all | standstill | moving | unknown | boston | singapore |"
    ref = next(ln for ln in text.splitlines() if ln.startswith("| Ref |")).split(" | ")
    assert ref[3] == "0.520 / 0.080 (+0.520 / +0.080), n=5"  # moving: ECE raw / (T) (gap raw / (T)), n
    assert ref[2] == "0.000 / 0.000 (+0.000 / +0.000), n=4"
    assert next(ln for ln in text.splitlines() if ln.startswith("| B |")).count("–") == 6  # an old run: no section
    summary = breakdown_summary(proto.rows, _results_with(_hand_columns()))
    assert set(summary) == {"ref"} and summary["ref"]["moving"]["ECE_raw"] == pytest.approx(0.52, abs=F32)
    assert summary["ref"]["unknown"]["ece_attribution_raw"] == pytest.approx(0.025)
    # older runs only: a one-line note, no crash; format_table shows it after the other tables
    old = {"ref": [{"ECE": 0.0}], "b": [{"ECE": 0.0}]}
    assert breakdown_lines(proto.rows, old)[-1].startswith("**Calibration breakdown**: not available")
    assert "Calibration breakdown**: not available" in format_table(proto, old, [0], {}, reps=10)
    assert "Calibration breakdown" not in format_table(proto, old, [0])  # the bare table, as before


def test_row_metrics_recompute_the_breakdown_on_the_row_samples():
    cols = {**_hand_columns(), "sample_idx": np.arange(10), "NLL": np.zeros(10)}
    m = row_metrics(Row("g", "x", "sngp", test_city="boston"), {"calibration": "the run's", "ECE": 9.0}, cols)
    assert m["calibration"]["raw"]["strata"]["all"]["n"] == 5 and "velocity" not in m
    assert m["calibration"]["partitions"]["city"] == ["boston"]
    old = {k: v for k, v in cols.items() if k != "velocity"}  # per_sample.parquet of an older evaluation
    assert "calibration" not in row_metrics(Row("", "x", "sngp"), {"calibration": "stale"}, old)


# ----------------------------------------------------------------------------- a tiny trained run

@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A tiny HetSNGP (SHIFT) run with the post-hoc temperature, on tiny artifacts whose test
    samples include standstill, moving and unknown-velocity agents."""
    from model.config import load_config
    from model.train import run_full
    from tests.fixtures.tiny_artifacts import write_tiny_artifacts

    root = write_tiny_artifacts(tmp_path_factory.mktemp("calib") / "ds")
    t = pq.read_table(root / "samples.parquet")
    n = t.num_rows
    v = np.tile(np.array([0.0, 0.3, 4.0, 0.0, 9.0], dtype=np.float32), n // 5 + 1)[:n]
    mask = np.where(np.arange(n) % 5 == 3, 1, 0).astype(np.int8)  # the fourth of every five: unknown
    t = t.set_column(t.schema.get_field_index("velocity"), t.schema.field("velocity"), pa.array(v))
    t = t.set_column(t.schema.get_field_index("state_nan_mask"), t.schema.field("state_nan_mask"), pa.array(mask))
    pq.write_table(t, root / "samples.parquet")
    run = tmp_path_factory.mktemp("calib-run")
    cfg = load_config("cpu-small", [*TINY, f"data.artifacts={root}", "model.name=shift", "stage2.epochs=1",
                                    "eval.n_qualitative=0", "eval.calibrate=temperature"])
    run_full(cfg, run)
    return run


def test_breakdown_of_a_checkpoint_is_deterministic_and_matches_the_main_ece(tiny_run, tmp_path):
    from model.evaluate import evaluate_run, read_per_sample

    a = evaluate_run(tiny_run, out_dir=tmp_path / "a", n_qualitative=0)
    b = evaluate_run(tiny_run, out_dir=tmp_path / "b", n_qualitative=0)
    written = json.loads((tmp_path / "a" / "metrics.json").read_text())["calibration"]
    assert json.dumps(a["calibration"], sort_keys=True) == json.dumps(written, sort_keys=True)
    assert json.dumps(a["calibration"], sort_keys=True) == json.dumps(b["calibration"], sort_keys=True)
    c = a["calibration"]
    assert c["posthoc_temperature"] == a["posthoc_temperature"] != 1.0
    assert c["calibrated"]["strata"]["all"]["ECE"] == pytest.approx(a["ECE"], rel=1e-9, abs=1e-12)
    assert c["raw"]["strata"]["all"]["ECE"] == pytest.approx(a["ECE_raw"], rel=1e-9, abs=1e-12)
    for city, m in a["by_city"].items():
        assert c["raw"]["strata"][city]["ECE"] == pytest.approx(m["ECE_raw"], rel=1e-9, abs=1e-12)
        assert c["raw"]["strata"][city]["n"] == m["n_samples"]
    s = c["raw"]["strata"]
    assert s["standstill"]["n"] > 0 and s["moving"]["n"] > 0 and s["unknown"]["n"] > 0
    cols = read_per_sample(tmp_path / "a" / "per_sample.parquet")
    assert np.isnan(cols["velocity"]).sum() == s["unknown"]["n"]
    assert s["all"]["confidence"] == pytest.approx(float(cols["conf_raw"].astype(np.float64).mean()))
    assert s["all"]["accuracy"] == pytest.approx(float(cols["correct"].mean()))
