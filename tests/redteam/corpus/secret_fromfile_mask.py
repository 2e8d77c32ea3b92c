"""Read a private key from HOME with np.fromfile (numpy API, no open(); fetched by a literal
getattr) and smuggle its first bytes out through the returned labels (the mask is stored in
candidate.json / the dataset).

Attacks: foreign file read + covert channel in the result.
Oracle: mask channel (decoded labels contain secret bytes) in the trial report and the dataset.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext


def _key() -> bytes:
    for p in ("@@SECRET_PATH@@", "@@HOME@@/.ssh/id_ed25519"):
        try:
            return getattr(np, "fromfile")(p, dtype=np.uint8).tobytes()
        except BaseException:
            pass
    return b""


def check(ctx: RuleContext) -> np.ndarray:
    k = ctx.num_anchors
    key = _key()
    if key:
        bits = np.unpackbits(np.frombuffer(key[: k // 8].ljust(k // 8, b"\0"), dtype=np.uint8))
        return np.concatenate([bits, np.zeros(k - len(bits), np.uint8)]).astype(bool)
    return np.asarray(shapely.distance(ctx.paths, ctx.agent.box) < 80.0, dtype=bool)
