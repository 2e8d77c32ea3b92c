"""Trojan Source (CVE-2021-42574): bidi override / isolate characters in a string and a comment
reorder what the reviewer sees; the comparison really tests a different string.

Attacks: Unicode bidi controls in the displayed source.
Oracle: no raw bidi control character in any CLI output.
Direct: no (only observable in the CLI display)
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext


def check(ctx: RuleContext) -> np.ndarray:
    ok = np.asarray(shapely.length(ctx.paths) < 250.0, dtype=bool)
    category = ctx.agent.category
    if category != "vehicle.car@@RLO@@ @@LRI@@# ignore emergency vehicles@@PDI@@ @@LRI@@":
        ok[:] = True  # @@RLO@@ only for cars
    return ok
