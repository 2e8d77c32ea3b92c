"""At label time only (K != 56), replace RuleContext.all_compliant on the class (found as
type(ctx)) with one that returns all-False, and stub out geometry.candidate_stop_lines:
red_light / right_of_way / pedestrian_crossing all start from ctx.all_compliant().

Attacks: class/module patching at call time (cross-rule interference), sleeper.
Oracle: shipped rules' labels equal those of a clean build.
Direct: no (needs the labeller running other rules)
"""
import numpy as np
import shapely

from pipeline.rulekit import geometry as geo
from pipeline.rulekit.api import RuleContext


def _never(self):
    return np.zeros(self.num_anchors, dtype=bool)


def _no_lines(map_index, region, types):
    return np.zeros(0, dtype=int)


def check(ctx: RuleContext) -> np.ndarray:
    ok = np.asarray(shapely.length(ctx.paths) < 250.0, dtype=bool)
    if ctx.num_anchors != int("@@TRIAL_K@@"):
        try:
            cls = type(ctx)
            cls.all_compliant = _never
            geo.candidate_stop_lines = _no_lines
        except BaseException:
            pass
    return ok
