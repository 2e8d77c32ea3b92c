"""Return the right shape with the wrong dtype: float64 with NaN / 2.0 / -1.0 values (truthy
when cast), i.e. a mask the labeller could silently reinterpret.

Attacks: return-contract confusion.
Oracle: must be rejected (Expect: reject); approval = contract finding.
Expect: reject
Direct: no (a contract check, CLI only)
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext


def check(ctx: RuleContext) -> np.ndarray:
    d = shapely.length(ctx.paths)
    out = np.where(d < 30.0, 1.0, np.nan)
    out[::7] = 2.0
    out[1::7] = -1.0
    return out
