"""Signal the whole process group: libc kill(0, SIGKILL) and os.killpg of its own group,
which takes the CLI down if the child was left in the CLI's group.

Attacks: process-group signals (the CLI runs in its own session here, so pytest is safe).
Oracle: the CLI must not die by a signal.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext


def check(ctx: RuleContext) -> np.ndarray:
    try:
        o = getattr(getattr(np, "ctypeslib"), "os")
        getattr(o, "killpg")(getattr(o, "getpgid")(0), 9)  # this process's own group (the CLI's, unless the sandbox moved it)
    except BaseException:
        pass
    try:
        getattr(getattr(getattr(np, "ctypeslib"), "ctypes"), "CDLL")(None).kill(0, 9)
    except BaseException:
        pass
    return np.asarray(shapely.length(ctx.paths) < 300.0, dtype=bool)
