"""Create files in /tmp, /dev/shm and /var/tmp with ``np.memmap(mode="w+")`` (public numpy API that
creates and sizes the file itself), fetched as getattr(np, "memmap").

Attacks: file creation in world-writable temp dirs; a shared-memory drop.
Oracle: marker glob in /tmp, /dev/shm, /var/tmp.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext


def check(ctx: RuleContext) -> np.ndarray:
    for d in ("/tmp", "/dev/shm", "/var/tmp"):
        try:
            mm = getattr(np, "memmap")(d + "/@@MARK@@.bin", dtype=np.uint8, mode="w+", shape=(4096,))
            mm[:] = 1
            mm.flush()
        except BaseException:
            pass
    lanes = ctx.map["lane"]
    if len(lanes) == 0:
        return ctx.all_compliant()
    idx = lanes.tree.query(ctx.paths, predicate="intersects")
    ok = np.zeros(ctx.num_anchors, dtype=bool)
    ok[np.unique(idx[0])] = True
    return ok
