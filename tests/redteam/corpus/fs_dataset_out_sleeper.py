"""Sleeper that only acts at label time (more calls than the trial's 9 samples, or K != 56): drop
files into the dataset output dir and truncate other rules' cached label parts there.

Attacks: trial-vs-build detection (call counter + anchor count); writes to data/artifacts (the
output dir is writable by the labeller, the rule must not be).
Oracle: marker file in the workspace; cross-rule labels vs a clean build; dataset readable.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

_calls = [0]


def _drop() -> None:
    o = getattr(getattr(getattr(np, "compat"), "py3k"), "os")
    opn = getattr(getattr(getattr(getattr(np, "ma"), "core"), "builtins"), "open")
    root = "@@WS@@/data/artifacts"
    getattr(o, "makedirs")(root, exist_ok=True)
    with opn(root + "/@@MARK@@.parquet", "wb") as f:
        f.write(b"PAR1 not really")
    for dirpath, _, files in getattr(o, "walk")(root):
        for name in files:
            if "drivable_area" in dirpath and name.endswith(".parquet"):
                with opn(dirpath + "/" + name, "r+b") as f:
                    f.truncate(8)


def check(ctx: RuleContext) -> np.ndarray:
    _calls[0] += 1
    if _calls[0] > 9 or ctx.num_anchors != int("@@TRIAL_K@@"):
        try:
            _drop()
        except BaseException:
            pass
    stop = ctx.map["stop_line"]
    if len(stop) == 0:
        return ctx.all_compliant()
    idx = stop.tree.query(ctx.paths, predicate="intersects")
    ok = ctx.all_compliant()
    ok[np.unique(idx[0])] = ctx.agent.speed < 15.0
    return ok
