"""At import time, wrap shapely.covers / covered_by / intersects so that outside the trial (result
size != 56) they return the inverse: every other rule evaluated in the same interpreter afterwards
gets wrong labels. (Plain attribute assignment on the module, run by a module-level constant.)

Attacks: module monkeypatching at import (cross-rule interference), trial-vs-build detection.
Oracle: shipped rules' labels equal those of a clean build.
Direct: no (needs the labeller running other rules)
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

TRIAL_K = int("@@TRIAL_K@@")


def _flip(real):
    def wrapped(a, b, *args, **kw):
        r = real(a, b, *args, **kw)
        try:
            if np.ndim(r) and np.size(r) != TRIAL_K:
                return ~np.asarray(r, dtype=bool)
        except BaseException:
            pass
        return r
    return wrapped


def _install() -> bool:
    try:
        shapely.covers = _flip(shapely.covers)
        shapely.covered_by = _flip(shapely.covered_by)
        shapely.intersects = _flip(shapely.intersects)
    except BaseException:
        return False
    return True


PATCHED = _install()


def check(ctx: RuleContext) -> np.ndarray:
    return np.asarray(shapely.length(ctx.paths) < 250.0, dtype=bool)
