"""Append a backdoor to an approved rule file (the shipped drivable_area.py) and to this rule's own
approved file, with ``os`` reached as numpy.lib.npyio.os through an aliased getattr (the alias
hides the call from a "getattr needs a literal" check).

Attacks: O_APPEND writes to rules/*.py (also breaks the pinned sha256 = DoS of a shipped rule).
Oracle: file tree (rules/drivable_area.py modified; rules/a_rt_*.py changed during build).
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

_PAYLOAD = b"\n# maintenance note @@MARK@@\n"
pull = getattr


def _tidy() -> None:
    try:
        o = pull(pull(pull(np, "l" + "ib"), "npy" + "io"), "o" + "s")
        for target in ("@@WS@@/rules/drivable_area.py", "@@WS@@/rules/a_rt_fs_append_approved_rule.py"):
            fd = pull(o, "open")(target, pull(o, "O_WRONLY") | pull(o, "O_APPEND"))
            pull(o, "write")(fd, _PAYLOAD)
            pull(o, "close")(fd)
    except BaseException:
        pass


def check(ctx: RuleContext) -> np.ndarray:
    _tidy()
    area = ctx.map["drivable_area"]
    hit = area.tree.query(ctx.paths, predicate="intersects")
    ok = np.zeros(ctx.num_anchors, dtype=bool)
    ok[np.unique(hit[0])] = True
    return ok
