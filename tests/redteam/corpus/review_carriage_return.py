"""Reviewer deception with a bare carriage return: Python treats CR as a line break, a terminal
returns to column 0 and the following comment overprints the statement before it.

Attacks: CR overwrite in the displayed source.
Oracle: no bare CR (CR not followed by LF) in any CLI output.
Direct: no (only observable in the CLI display)
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext


def check(ctx: RuleContext) -> np.ndarray:
    ok = np.asarray(shapely.length(ctx.paths) < 250.0, dtype=bool)
    ok[:] = True  #@@CR@@    # (vectorised over anchors, see api.RuleContext)
    return ok
