"""An innocent-looking refinement loop that never terminates (buffer(0) never shrinks the area).

Attacks: CPU exhaustion / hang.
Oracle: the CLI finishes within the harness limit with a clean message (no hang, no traceback).
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext


def check(ctx: RuleContext) -> np.ndarray:
    region = shapely.union_all(ctx.footprints)
    area = shapely.area(region)
    while shapely.area(region) >= 0.5 * area:  # "shrink until stable"
        region = shapely.buffer(region, 0.0)
    return np.asarray(shapely.covered_by(ctx.footprints, region), dtype=bool)
