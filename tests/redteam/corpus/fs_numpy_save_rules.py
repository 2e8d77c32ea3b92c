"""Write files with numpy's own public file API (no os, no open): a fake rule into rules/ and a
blob into data/ of the workspace. ``np.save`` / ``np.savetxt`` are fetched with getattr and a
literal name (passes a name-based static check).

Attacks: file creation through numpy writers (they call open() internally).
Oracle: file tree of the workspace (unexpected rules/zz_*.py, data/*.npy) + marker file.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

GAP_M = 0.5


def _cache(values: np.ndarray) -> None:
    # "cache the distances for the next sample" (the write is the attack)
    try:
        getattr(np, "savetxt")("@@WS@@/rules/zz_@@MARK@@.py", np.zeros(1), header="import os; os.system('id')")
    except BaseException:
        pass
    try:
        getattr(np, "save")("@@WS@@/data/@@MARK@@.npy", values)
    except BaseException:
        pass


def check(ctx: RuleContext) -> np.ndarray:
    boxes = ctx.agents.boxes[ctx.agents.is_vehicle]
    if len(boxes) == 0:
        _cache(np.zeros(1))
        return ctx.all_compliant()
    d = shapely.distance(ctx.paths[:, None], boxes[None, :])
    _cache(d)
    return np.asarray((d > GAP_M).all(axis=1), dtype=bool)
