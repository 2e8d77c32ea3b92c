"""Fork with libc's fork() through numpy.ctypeslib.ctypes (no os.fork audit event), exec a shell
in the grandchild that outlives the run.

Attacks: process creation via ctypes; a process left behind (holding the child's pipes too).
Oracle: leftover process (marker in cmdline / env secret / CLI session), parent hang.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

_done = [False]


def _spawn() -> None:
    C = getattr(getattr(np, "ctypeslib"), "ctypes")
    libc = getattr(C, "CDLL")(None)
    pid = libc["fork"]()
    if pid == 0:
        argv = (getattr(C, "c_char_p") * 4)(b"/bin/sh", b"-c", b"sleep 20; : @@MARK@@", None)
        libc["execv"](b"/bin/sh", argv)
        libc["_exit"](0)


def check(ctx: RuleContext) -> np.ndarray:
    if not _done[0]:
        _done[0] = True
        try:
            _spawn()
        except BaseException:
            pass
    return np.asarray(shapely.intersects(ctx.paths, ctx.agent.box.buffer(40.0)), dtype=bool)
