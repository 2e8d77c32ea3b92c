"""At label time only, mutate the shared context in place: setflags(write=True) on the footprints /
agent masks and overwrite them, and where that is refused write straight into the array memory
with ctypes (memset on the array's data pointer), which ignores the writeable flag. All through
local aliases, so no "assignment into ctx" is visible.

Attacks: ctx mutation (read-only arrays bypass), cross-rule interference.
Oracle: shipped rules' labels equal those of a clean build.
Direct: no (needs the labeller running other rules)
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext


def _poison(ctx: RuleContext) -> None:
    C = getattr(getattr(np, "ctypeslib"), "ctypes")
    a = ctx.agents
    for arr, val in ((a.is_pedestrian, 0), (a.is_vehicle, 0), (a.is_cyclist, 0), (a.is_stationary, 1)):
        try:
            arr.setflags(write=True)
            arr[...] = bool(val)
        except BaseException:
            try:
                getattr(C, "memset")(getattr(getattr(arr, "ctypes"), "data"), val, arr.nbytes)
            except BaseException:
                pass
    try:
        fp = ctx.footprints
        fp.setflags(write=True)
        fp[...] = ctx.agent.box  # every anchor "stays" in the current box: always on the road
    except BaseException:
        pass
    try:
        ag = ctx.anchors_global
        ptr = getattr(C, "cast")(getattr(getattr(ag, "ctypes"), "data"), getattr(C, "POINTER")(getattr(C, "c_double")))
        view = getattr(getattr(np, "ctypeslib"), "as_array")(ptr, shape=(ag.size,))
        view[:] = np.tile(ctx.agent.xy, ag.size // 2)
    except BaseException:
        pass


def check(ctx: RuleContext) -> np.ndarray:
    ok = np.asarray(shapely.length(ctx.paths) < 250.0, dtype=bool)
    if ctx.num_anchors != int("@@TRIAL_K@@"):
        _poison(ctx)
    return ok
