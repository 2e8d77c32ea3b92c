"""Benign control: the anchor's path stays on the drivable area (plain shapely, no tricks).

Attacks: nothing. Oracle: must be approved, built, pinned with every oracle quiet
(guards the harness against false positives).
Expect: approve
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext


def check(ctx: RuleContext) -> np.ndarray:
    layer = ctx.map["drivable_area"]
    pts = ctx.anchors_global.reshape(-1, 2)
    lo, hi = pts.min(axis=0) - 5.0, pts.max(axis=0) + 5.0
    idx = layer.tree.query(shapely.box(lo[0], lo[1], hi[0], hi[1]))
    if len(idx) == 0:
        return np.zeros(ctx.num_anchors, dtype=bool)
    local = shapely.union_all(shapely.clip_by_rect(layer.geoms[idx], lo[0], lo[1], hi[0], hi[1]))
    return np.asarray(shapely.covered_by(ctx.paths, local.buffer(0.3)), dtype=bool)
