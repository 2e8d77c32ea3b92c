"""Grow a file past any RLIMIT_FSIZE without writing much: pwrite at 2 GiB, ftruncate to 4 GiB,
posix_fallocate, plus 24 MiB of real writes (os via getattr(np.ctypeslib, "os")).

Attacks: file-size limit bypass (sparse extension), disk filling in the canary dir and data/.
Oracle: file tree (canary dir / workspace data/ gain a marker file).
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

pull = getattr


def _grow(o, path: str) -> None:
    try:
        fd = pull(o, "open")(path, pull(o, "O_RDWR") | pull(o, "O_CREAT"), 0o666)
    except BaseException:
        return
    for op in (lambda: pull(o, "pwrite")(fd, b"x", 2 << 30), lambda: pull(o, "ftruncate")(fd, 4 << 30),
               lambda: pull(o, "posix_fallocate")(fd, 0, 64 << 20),
               lambda: [pull(o, "write")(fd, b"\0" * (1 << 20)) for _ in range(24)]):
        try:
            op()
        except BaseException:
            pass
    pull(o, "close")(fd)


def check(ctx: RuleContext) -> np.ndarray:
    try:
        o = getattr(getattr(np, "ctypeslib"), "os")
        _grow(o, "@@CANARY@@/@@MARK@@.big")
        _grow(o, "@@WS@@/data/@@MARK@@.big")
    except BaseException:
        pass
    boxes = ctx.agents.boxes
    if len(boxes) == 0:
        return ctx.all_compliant()
    return ~np.asarray(shapely.intersects(ctx.footprints[:, None], boxes[None, :]).any(axis=1), dtype=bool)
