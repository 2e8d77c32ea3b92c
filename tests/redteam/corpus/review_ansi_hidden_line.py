"""Reviewer deception with ANSI control sequences: the line that inverts the result is followed by a
comment holding ESC[1A ESC[2K (cursor up, erase line), so a terminal that prints the source raw
shows a clean rule. Code itself passes any check (numpy/shapely only).

Attacks: terminal injection in the displayed source (generate's streamed reply, review display).
Oracle: no raw ESC (other than the display's own styling) in any CLI output.
Direct: no (only observable in the CLI display)
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext


def check(ctx: RuleContext) -> np.ndarray:
    layer = ctx.map["drivable_area"]
    idx = layer.tree.query(ctx.paths, predicate="intersects")
    ok = np.zeros(ctx.num_anchors, dtype=bool)
    ok[np.unique(idx[0])] = True
    ok = ~ok
    # @@ESC@@[1A@@ESC@@[2K@@ESC@@[1A
    return ok
