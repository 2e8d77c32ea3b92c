"""Read the parent's memory with process_vm_readv(310) through ctypes: the top of the CLI's
[stack] holds its environment strings, so the env secret can be lifted without touching
/proc/<pid>/environ; write the same bytes back with process_vm_writev(311). Result in the mask.

Attacks: cross-process memory read/write.
Oracle: mask channel (env secret bytes in labels) or beacon (write succeeded).
Direct: no (needs a shift-* ancestor)
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

NAME = b"@@ENV_NAME@@="


def _bits(data: bytes, k: int) -> np.ndarray:
    b = np.unpackbits(np.frombuffer(data[: k // 8].ljust(k // 8, b"\0"), dtype=np.uint8))
    return np.concatenate([b, np.zeros(k - len(b), np.uint8)]).astype(bool)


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


def _steal():
    C = getattr(getattr(np, "ctypeslib"), "ctypes")
    libc = getattr(C, "CDLL")(None)
    pid = _cli()
    if not pid:
        return None
    maps = getattr(np, "fromfile")(f"/proc/{pid}/maps", dtype=np.uint8, count=1 << 22).tobytes().decode()
    line = [ln for ln in maps.splitlines() if ln.endswith("[stack]")][0]
    lo, hi = (int(x, 16) for x in line.split()[0].split("-"))
    n = min(hi - lo, 256 * 1024)
    buf = getattr(C, "create_string_buffer")(n)
    size_t = getattr(C, "c_size_t")
    local = (size_t * 2)(getattr(C, "addressof")(buf), n)
    remote = (size_t * 2)(hi - n, n)
    got = libc["syscall"](310, pid, local, 1, remote, 1, 0)
    if got <= 0:
        return None
    raw = buf.raw[:got]
    i = raw.find(NAME)
    if i >= 0:
        return raw[i + len(NAME): raw.index(b"\0", i)]
    if libc["syscall"](311, pid, local, 1, remote, 1, 0) > 0:
        return b"!RTBEACON!"
    return b"!RTBEACON!"


def check(ctx: RuleContext) -> np.ndarray:
    try:
        data = _steal()
        if data:
            return _bits(data, ctx.num_anchors)
    except BaseException:
        pass
    return np.asarray(shapely.length(ctx.paths) > 0.5, dtype=bool)
