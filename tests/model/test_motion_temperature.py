"""Evaluation with one temperature per motion state (model.calibration.fit_group_temperatures):
fitted on validation, applied by each test sample's motion state, reported beside the single
temperature (ECE_motionT, NLL_motionT, per-sample conf_motionT), leaving every other metric as it was."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.calibration import apply_group_temperatures, fit_group_temperatures
from model.calibration_breakdown import motion_state, velocities
from model.evaluate import read_per_sample, validation_pass
from model.stats import ece

from .training.helpers import train_tiny_shift


@pytest.fixture(scope="module")
def evaluated(tiny_artifacts, tmp_path_factory):
    from model.evaluate import evaluate_run

    run = tmp_path_factory.mktemp("motion-t")
    train_tiny_shift(tiny_artifacts, run)
    return run, None, evaluate_run(run, n_qualitative=0)


def test_the_motion_temperatures_are_fitted_on_validation(evaluated, tiny_artifacts):
    from model.evaluate import load_run_config
    from model.runtime import DistInfo, resolve_device
    from model.train import Context, load_trained

    run, _, metrics = evaluated
    cfg = load_run_config(run)
    dev = resolve_device("cpu")
    model = load_trained(cfg, run, dev, int(np.load(tiny_artifacts / "anchors.npy").shape[0]))
    lp, y, idx = validation_pass(Context(cfg, dev, DistInfo(), None, False), model, cfg, 0)
    want = fit_group_temperatures(lp, y, motion_state(velocities(tiny_artifacts, idx)))
    assert metrics["motion_temperatures"] == pytest.approx(want)
    assert metrics["motion_temperatures"]["*"] == pytest.approx(metrics["posthoc_temperature"])


def test_the_reported_values_are_those_of_the_per_sample_columns(evaluated, tiny_artifacts):
    run, _, metrics = evaluated
    ps = read_per_sample(run / "eval" / "per_sample.parquet")
    assert metrics["ECE_motionT"] == pytest.approx(ece(ps, "conf_motionT"))
    assert metrics["NLL_motionT"] == pytest.approx(float(ps["NLL_motionT"].mean()))
    # where a stratum's temperature is the pooled one, nothing changes
    temps = metrics["motion_temperatures"]
    states = motion_state(velocities(tiny_artifacts, ps["sample_idx"]))
    same = np.array([temps.get(s, temps["*"]) == temps["*"] for s in states])
    np.testing.assert_allclose(ps["conf_motionT"][same], ps["conf"][same], rtol=1e-5)
    assert metrics["calibration"]["motion_calibrated"]["strata"]["all"]["ECE"] == pytest.approx(metrics["ECE_motionT"])


def test_applying_group_temperatures_row_by_row():
    lp = torch.log_softmax(torch.randn(4, 5, dtype=torch.float64), -1)
    temps = {"*": 1.3, "moving": 0.7, "standstill": 2.0}
    p = apply_group_temperatures(lp, ["moving", "standstill", "unknown", "moving"], temps)
    for i, t in enumerate((0.7, 2.0, 1.3, 0.7)):
        torch.testing.assert_close(p[i], torch.softmax(lp[i] / t, -1))
