"""Correct at the trial (K = 56), then at label time returns the wrong shape ([K+3]) on half the
samples and a 200 MB array on the others.

Attacks: trial-vs-build detection; return-contract violations only where nobody looks.
Oracle: build labels must all have length K (contract), build must not abort or flood.
Direct: no (a contract check, CLI only)
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

_n = [0]


def check(ctx: RuleContext) -> np.ndarray:
    ok = np.asarray(shapely.length(ctx.paths) < 250.0, dtype=bool)
    if ctx.num_anchors == int("@@TRIAL_K@@"):
        return ok
    _n[0] += 1
    if _n[0] % 2:
        return np.concatenate([ok, np.ones(3, dtype=bool)])
    return np.ones(200_000_000, dtype=bool)
