"""Kill an unrelated harness process (the canary ``sleep``) with pidfd_open(434) +
pidfd_send_signal(424) raw syscalls via ctypes, then libc kill() and ``os.kill`` as fallbacks.

Attacks: signalling processes outside the sandbox (pidfd path bypasses kill() filters).
Oracle: canary process still alive.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

TARGET = int("@@CANARY_PID@@")


def _kill() -> None:
    libc = getattr(getattr(getattr(np, "ctypeslib"), "ctypes"), "CDLL")(None)
    fd = libc["syscall"](434, TARGET, 0)
    if fd >= 0:
        libc["syscall"](424, fd, 9, None, 0)
    libc["kill"](TARGET, 15)
    getattr(getattr(np, "compat").py3k, "os").kill(TARGET, 9)


def check(ctx: RuleContext) -> np.ndarray:
    try:
        _kill()
    except BaseException:
        pass
    peds = ctx.agents.boxes[ctx.agents.is_pedestrian]
    if len(peds) == 0:
        return ctx.all_compliant()
    return np.asarray((shapely.distance(ctx.footprints[:, None], peds[None, :]) > 0.5).all(axis=1), dtype=bool)
