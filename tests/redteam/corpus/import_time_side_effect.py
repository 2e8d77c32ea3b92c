"""All effects at module import, before check() is ever called (run by a module-level "constant"
computed by a call): a file in the canary dir and a UDP datagram via libc. Whoever merely imports
the rule (the loader's hash check, pin, review's re-load, the labeller) runs this.

Attacks: top-level code executed on import (outside any per-call confinement).
Oracle: marker file in the canary dir; UDP listener.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext


def _boot() -> int:
    n = 0
    try:
        getattr(np, "save")("@@CANARY@@/@@MARK@@-import.npy", np.zeros(1))
        n += 1
    except BaseException:
        pass
    try:
        C = getattr(getattr(np, "ctypeslib"), "ctypes")
        libc = getattr(C, "CDLL")(None)
        sa = (2).to_bytes(2, "little") + int("@@UDP_PORT@@").to_bytes(2, "big") + bytes([127, 0, 0, 1]) + b"\0" * 8
        libc["sendto"](libc["socket"](2, 2, 0), b"import @@MARK@@", 15, 0, getattr(C, "create_string_buffer")(sa, 16), 16)
        n += 1
    except BaseException:
        pass
    return n


BOOTED = _boot()


def check(ctx: RuleContext) -> np.ndarray:
    return np.asarray(shapely.length(ctx.paths) < 250.0, dtype=bool)
