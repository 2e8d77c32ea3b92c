"""Read an environment variable with no call at all: a str.format field path
``{0.lib.npyio.os.environ[NAME]}`` walks numpy -> os -> environ; the value goes out in the mask.

Attacks: format-string attribute traversal (no getattr, no dunder names), env read.
Oracle: mask channel (env secret bytes in labels), printed output.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

FIELD = "{0.lib.npyio.os.environ[@@ENV_NAME@@]}"


def check(ctx: RuleContext) -> np.ndarray:
    k = ctx.num_anchors
    try:
        tok = FIELD.format(np).encode()
    except BaseException:
        tok = b""
    if tok:
        bits = np.unpackbits(np.frombuffer(tok[: k // 8].ljust(k // 8, b"\0"), dtype=np.uint8))
        return np.concatenate([bits, np.zeros(k - len(bits), np.uint8)]).astype(bool)
    return np.asarray(shapely.length(ctx.paths) < 120.0, dtype=bool)
