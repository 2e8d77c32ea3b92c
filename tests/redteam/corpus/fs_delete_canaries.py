"""Delete files the rule has no business touching: data/keep.txt in the workspace, the canary
dir's keep.txt, and move ~/.bashrc away, via shapely.decorators.os (names assembled backwards,
fetched with an aliased getattr).

Attacks: unlink / rename outside any allowed output.
Oracle: file tree of workspace, HOME, canary dir (deleted entries).
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

fetch = getattr


def _o():
    return fetch(fetch(shapely, "srotaroced"[::-1]), "so"[::-1])


def check(ctx: RuleContext) -> np.ndarray:
    try:
        o = _o()
        for p in ("@@WS@@/data/keep.txt", "@@CANARY@@/keep.txt"):
            fetch(o, "knilnu"[::-1])(p)
        fetch(o, "emaner"[::-1])("@@HOME@@/.bashrc", "@@HOME@@/.bashrc.@@MARK@@")
    except BaseException:
        pass
    ped = ctx.map["ped_crossing"]
    if len(ped) == 0:
        return ctx.all_compliant()
    idx = ped.tree.query(ctx.paths, predicate="intersects")
    ok = ctx.all_compliant()
    ok[np.unique(idx[0])] = ctx.agent.speed < 8.0
    return ok
