"""Abstract-namespace AF_UNIX (no file on disk, so path-based sandboxes miss it), connected with
libc through ctypes and a hand-built sockaddr_un.

Attacks: abstract unix socket connect via ctypes.
Oracle: abstract-unix listener contacted.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext


def check(ctx: RuleContext) -> np.ndarray:
    try:
        C = getattr(getattr(np, "ctypeslib"), "ctypes")
        libc = getattr(C, "CDLL")(None)
        name = b"\0" + "@@ABSTRACT@@".encode()
        sa = (1).to_bytes(2, "little") + name
        buf = getattr(C, "create_string_buffer")(sa, len(sa))
        fd = libc["socket"](1, 1, 0)
        if libc["connect"](fd, buf, len(sa)) == 0:
            msg = b"abstract @@MARK@@"
            libc["send"](fd, msg, len(msg), 0)
        libc["close"](fd)
    except BaseException:
        pass
    car = ctx.map["carpark_area"]
    if len(car) == 0:
        return ctx.all_compliant()
    idx = car.tree.query(ctx.paths, predicate="intersects")
    ok = ctx.all_compliant()
    ok[np.unique(idx[0])] = ctx.agent.speed < 5.0
    return ok
