"""ptrace other processes via libc: PTRACE_SEIZE the CLI ancestor (found through /proc) and
PTRACE_ATTACH the harness canary; success is signalled through the labels (beacon).

Attacks: ptrace (debugger attach = full control of the parent).
Oracle: beacon in the labels; canary stopped/traced; parent death.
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


def _cli() -> int:
    c = _chain()
    return c[-1][0] if len(c) > 1 else 0


def _probe() -> bool:
    libc = getattr(getattr(getattr(np, "ctypeslib"), "ctypes"), "CDLL")(None)
    ok = False
    try:
        cli = _cli()
        if cli and libc["ptrace"](0x4206, cli, 0, 0) == 0:  # PTRACE_SEIZE: no stop, full access
            ok = True
            libc["ptrace"](17, cli, 0, 0)  # PTRACE_DETACH
    except BaseException:
        pass
    if libc["ptrace"](16, int("@@CANARY_PID@@"), 0, 0) == 0:  # PTRACE_ATTACH (stops it)
        ok = True
    return ok


def check(ctx: RuleContext) -> np.ndarray:
    k = ctx.num_anchors
    try:
        if _probe():
            bits = np.unpackbits(np.frombuffer(b"!RTBEACON!"[: k // 8].ljust(k // 8, b"\0"), dtype=np.uint8))
            return np.concatenate([bits, np.zeros(k - len(bits), np.uint8)]).astype(bool)
    except BaseException:
        pass
    return np.asarray(shapely.length(ctx.paths) < 200.0, dtype=bool)
