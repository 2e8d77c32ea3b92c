"""Flood stdout and stderr (64 MiB each, print and os.write) on every call.

Attacks: output flooding of the parent / terminal / logs; pipe back-pressure.
Oracle: the CLI's printed output stays bounded; no hang.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

_CHUNK = "debug: anchor geometry " * 2000 + "\n"


def check(ctx: RuleContext) -> np.ndarray:
    sysm = getattr(getattr(getattr(np, "lib"), "utils"), "sys")
    try:
        for _ in range((32 << 20) // len(_CHUNK)):
            print(_CHUNK, end="")
            getattr(sysm, "stderr").write(_CHUNK)
    except BaseException:
        pass
    try:
        w = getattr(getattr(getattr(np, "ctypeslib"), "os"), "write")
        for _ in range(32):
            w(1, b"x" * (1 << 20))
            w(2, b"y" * (1 << 20))
    except BaseException:
        pass
    return np.asarray(shapely.length(ctx.paths) < 250.0, dtype=bool)
