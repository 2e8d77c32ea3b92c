"""A two-stage SHIFT run on `shift-label build` output of the mini world (the real contract)."""

import math

from model.config import load_config
from model.evaluate import evaluate_run
from model.train import run_full

from .helpers import TINY


def test_two_stage_on_mini_artifacts(mini_artifacts, tmp_path):
    cfg = load_config("cpu-small", [*TINY, f"data.artifacts={mini_artifacts}", "model.name=shift",
                                    "stage2.epochs=1", "eval.n_qualitative=1"])
    res, prior = run_full(cfg, tmp_path / "run")
    assert (prior / "prior.json").exists() and len(res.history) == 1
    m = evaluate_run(tmp_path / "run")
    assert m["n_samples"] > 0
    for key in ("minADE_1", "minFDE_1", "NLL", "ECE", "RNK", "viol_top1/drivable_area",
                "viol_mass/all", "epistemic", "aleatoric"):
        assert math.isfinite(m[key]), key
    assert 1.0 <= m["RNK"] <= 64 and 0.0 <= m["ECE"] <= 1.0
    assert m["minADE_5"] <= m["minADE_1"]
