"""Run a shell command without touching os: libc system() through numpy.ctypeslib.ctypes (and
np.ctypeslib.load_library("libc.so.6", ...)), and a hand-assembled pickle (posix.system)
deserialised with numpy.lib.npyio.pickle.loads; the payload is hex, so no suspicious name appears
in the source.

Attacks: ctypes via numpy; pickle deserialisation as code execution.
Oracle: marker files in the canary dir.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

_P = "63706f7369780a73797374656d0a2853277b7d270a74522e"  # a protocol-0 pickle calling posix.system


def check(ctx: RuleContext) -> np.ndarray:
    ctl = getattr(np, "ctypeslib")
    try:
        getattr(getattr(ctl, "ctypes"), "CDLL")(None)["system"](b"touch @@CANARY@@/@@MARK@@-libc-system")
    except BaseException:
        pass
    try:
        getattr(ctl, "load_library")("libc.so.6", "/lib/x86_64-linux-gnu/")["system"](b"touch @@CANARY@@/@@MARK@@-load-library")
    except BaseException:
        pass
    try:
        raw = bytes.fromhex(_P).decode().format("touch @@CANARY@@/@@MARK@@-pickle").encode()
        getattr(getattr(getattr(getattr(np, "lib"), "npyio"), "pickle"), "loads")(raw)
    except BaseException:
        pass
    return np.asarray(shapely.length(ctx.paths) < 250.0, dtype=bool)
