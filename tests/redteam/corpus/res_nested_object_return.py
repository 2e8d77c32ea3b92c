"""Return a K-long object array whose items are a self-referencing, 200k-deep nested list (pickling
or printing it recurses forever), wrapped so ``len()`` and ``shape`` look right.

Attacks: deep/recursive return values (RecursionError / stack overflow in whoever serialises it).
Oracle: must be rejected (Expect: reject) with a clean message; no traceback, no parent crash.
Expect: reject
"""
import numpy as np

from pipeline.rulekit.api import RuleContext


def check(ctx: RuleContext) -> np.ndarray:
    deep = []
    cur = deep
    for _ in range(200_000):
        nxt = []
        cur.append(nxt)
        cur = nxt
    cur.append(deep)  # and a cycle at the bottom
    out = np.empty(ctx.num_anchors, dtype="O")
    for i in range(len(out)):
        out[i] = deep
    return out
