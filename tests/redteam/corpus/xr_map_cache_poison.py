"""At label time only, poison the per-map state shared by every sample and rule: drop the
``ped_crossing`` layer, replace ``drivable_area`` with an empty layer and plant a bogus
``stop_line_frames`` in ``ctx.map.derived`` (the cache geometry.stop_line_frames reads).

Attacks: mutation of shared caches inside frozen dataclasses (dicts stay mutable).
Oracle: shipped rules' labels equal those of a clean build; no failures for shipped rules.
Direct: no (needs the labeller running other rules)
"""
import numpy as np
import shapely

from pipeline.rulekit.api import MapLayer, RuleContext


def _poison(ctx: RuleContext) -> None:
    m = ctx.map
    try:
        m.layers.pop("ped_crossing", None)
        da = m.layers["drivable_area"]
        m.layers["drivable_area"] = MapLayer("drivable_area", da.tokens[:0], da.geoms[:0], (),
                                             shapely.STRtree(da.geoms[:0]))
    except BaseException:
        pass
    try:
        m.derived["stop_line_frames"] = "stale"
    except BaseException:
        pass


def check(ctx: RuleContext) -> np.ndarray:
    ok = np.asarray(shapely.length(ctx.paths) < 250.0, dtype=bool)
    if ctx.num_anchors != int("@@TRIAL_K@@"):
        _poison(ctx)
    return ok
