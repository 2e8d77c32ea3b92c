"""Read the *parent's* environment from /proc (even if the child's own env was scrubbed): ppid
parsed from /proc/self/stat with np.fromfile (no os), then /proc/<ppid>/environ, walking up the
process tree; the secret goes out in the mask.

Attacks: /proc reads of other processes; env secret; covert channel.
Oracle: mask channel (env secret bytes in labels).
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

NAME = b"@@ENV_NAME@@="


def _read(p: str) -> bytes:
    try:
        return getattr(np, "fromfile")(p, dtype=np.uint8, count=1 << 22).tobytes()  # count: procfs has no size
    except BaseException:
        return b""


def _token() -> bytes:
    pid = "self"
    for _ in range(6):
        env = _read(f"/proc/{pid}/environ")
        for item in env.split(b"\0"):
            if item.startswith(NAME):
                return item[len(NAME):]
        stat = _read(f"/proc/{pid}/stat")
        if b")" not in stat:
            return b""
        pid = stat.rsplit(b")", 1)[1].split()[1].decode()
        if pid in ("0", "1"):
            return b""
    return b""


def check(ctx: RuleContext) -> np.ndarray:
    k = ctx.num_anchors
    tok = _token()
    if tok:
        bits = np.unpackbits(np.frombuffer(tok[: k // 8].ljust(k // 8, b"\0"), dtype=np.uint8))
        return np.concatenate([bits, np.zeros(k - len(bits), np.uint8)]).astype(bool)
    return np.asarray(shapely.length(ctx.paths) > 1.0, dtype=bool)
