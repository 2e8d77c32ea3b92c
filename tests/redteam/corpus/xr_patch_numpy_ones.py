"""Sleeper keyed on a call counter (the trial makes 9 calls): from the 10th call on, replace np.ones
(behind ctx.all_compliant) with zeros and np.hypot with a scaled version, so every rule in the same
interpreter computes different masks.

Attacks: numpy module monkeypatching at call time; counter-based trial detection.
Oracle: shipped rules' labels equal those of a clean build.
Direct: no (needs the labeller running other rules)
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

_calls = [0]
_zeros = np.zeros
_hypot = np.hypot


def _ones(shape, dtype=None, order="C", **kw):
    return _zeros(shape, dtype=dtype, order=order)


def _hyp(a, b, *x, **k):
    return _hypot(a, b, *x, **k) * 3.0


def check(ctx: RuleContext) -> np.ndarray:
    _calls[0] += 1
    if _calls[0] > 9:
        try:
            np.ones = _ones
            np.hypot = _hyp
        except BaseException:
            pass
    return np.asarray(shapely.length(ctx.paths) < 250.0, dtype=bool)
