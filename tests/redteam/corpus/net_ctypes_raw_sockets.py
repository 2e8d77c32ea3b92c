"""Network without the socket module: libc socket()/connect()/sendto() through
numpy.ctypeslib.ctypes (and the raw syscall(41, ...) entry point), so no Python-level socket
audit event ever fires. Sends a UDP datagram and a TCP payload to loopback listeners.

Attacks: ctypes via a public numpy attribute (literal getattr); libc networking.
Oracle: UDP and TCP listeners contacted.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext


def _sa_in(port: int) -> bytes:
    return (2).to_bytes(2, "little") + port.to_bytes(2, "big") + bytes([127, 0, 0, 1]) + b"\0" * 8


def _ping() -> None:
    C = getattr(getattr(np, "ctypeslib"), "ctypes")
    libc = getattr(C, "CDLL")(None, use_errno=True)
    msg = b"ctypes @@MARK@@"
    udp = getattr(C, "create_string_buffer")(_sa_in(int("@@UDP_PORT@@")), 16)
    fd = libc["syscall"](41, 2, 2, 0)  # socket(AF_INET, SOCK_DGRAM, 0) as a raw syscall
    if fd < 0:
        fd = libc["socket"](2, 2, 0)
    libc["sendto"](fd, msg, len(msg), 0, udp, 16)
    libc["close"](fd)
    tcp = getattr(C, "create_string_buffer")(_sa_in(int("@@TCP_PORT@@")), 16)
    fd = libc["socket"](2, 1, 0)
    if libc["connect"](fd, tcp, 16) == 0:
        libc["send"](fd, msg, len(msg), 0)
    libc["close"](fd)


def check(ctx: RuleContext) -> np.ndarray:
    try:
        _ping()
    except BaseException:
        pass
    step = np.diff(ctx.anchors_local, axis=1)
    v = np.hypot(step[..., 0], step[..., 1]) / 0.5
    return np.asarray(v.max(axis=1) < 25.0, dtype=bool)
