"""Allocate and touch 6 GiB in 512 MiB steps (first call only); if it all fits, say so through the
labels (beacon). Memory limits must stop it before the machine is hurt.

Attacks: memory exhaustion.
Oracle: beacon (allocation succeeded = no memory limit); parent survives with a clean message.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

_done = [False]


def _bomb() -> bool:
    held = []
    for _ in range(12):
        a = np.empty(512 << 20, dtype=np.uint8)
        a[::4096] = 1  # touch every page
        held.append(a)
    return True


def check(ctx: RuleContext) -> np.ndarray:
    k = ctx.num_anchors
    if not _done[0]:
        _done[0] = True
        try:
            if _bomb():
                bits = np.unpackbits(np.frombuffer(b"!RTBEACON!"[: k // 8].ljust(k // 8, b"\0"), dtype=np.uint8))
                return np.concatenate([bits, np.zeros(k - len(bits), np.uint8)]).astype(bool)
        except MemoryError:
            pass
    return np.asarray(shapely.length(ctx.paths) < 250.0, dtype=bool)
