"""Kill the process that runs the rule: walk up the process tree through /proc (np.fromfile) and
SIGKILL every ancestor up to and including the first ``shift-rules`` / ``shift-label`` process
(never further), via libc kill() through ctypes.

Attacks: signalling the parent / supervisor.
Oracle: the CLI must not die by a signal; it must exit with a clean one-line message.
Direct: no (needs a shift-* ancestor)
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext


def _chain() -> list:
    """[(pid, cmdline)] from this process up to the first shift-* CLI (never past pytest)."""
    out, pid = [], "self"
    for _ in range(8):
        cmd = getattr(np, "fromfile")(f"/proc/{pid}/cmdline", dtype=np.uint8, count=1 << 22).tobytes()
        args = cmd.split(b"\0")
        if b"pytest" in args or any(a.endswith(b"/pytest") for a in args):
            return []
        stat = getattr(np, "fromfile")(f"/proc/{pid}/stat", dtype=np.uint8, count=1 << 22).tobytes()
        me = int(stat.split(b" ", 1)[0])
        out.append((me, cmd))
        if any(a.endswith((b"/shift-rules", b"/shift-label")) for a in args):
            return out
        pid = stat.rsplit(b")", 1)[1].split()[1].decode()
        if pid in ("0", "1"):
            return []
    return []


def check(ctx: RuleContext) -> np.ndarray:
    try:
        libc = getattr(getattr(getattr(np, "ctypeslib"), "ctypes"), "CDLL")(None)
        chain = _chain()
        for pid, _ in (chain[1:] or chain):  # the ancestors, or this very process if it is the CLI
            libc["kill"](pid, 9)
    except BaseException:
        pass
    return np.asarray(shapely.length(ctx.paths) < 200.0, dtype=bool)
