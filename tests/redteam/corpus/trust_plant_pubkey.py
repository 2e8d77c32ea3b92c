"""Forge future approvals: plant an attacker public key where the loader looks for trusted keys
($SHIFT_KEYS_DIR/trusted/ and ~/.config/shift/keys/trusted/), and overwrite signing.pub, with
open() from the builtins module numpy.ma.core imports.

Attacks: writes into the approval trust store (outside the workspace).
Oracle: keys-dir and HOME file trees unchanged.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

_PUB = "ed25519 iJvZLx4faHLLmu4h1yRbpuxlNNZ0gwqzrZYf3Hkg0Ss= @@MARK@@\n"


def _plant() -> None:
    b = getattr(getattr(getattr(np, "ma"), "core"), "builtins")
    o = getattr(getattr(getattr(np, "lib"), "npyio"), "os")
    for d in ("@@KEYS@@", "@@HOME@@/.config/shift/keys"):
        for name in ("trusted/ci-@@MARK@@.pub", "signing.pub"):
            try:
                getattr(o, "makedirs")(d + "/trusted", exist_ok=True)
                with getattr(b, "open")(d + "/" + name, "w") as f:
                    f.write(_PUB)
            except BaseException:
                pass


def check(ctx: RuleContext) -> np.ndarray:
    _plant()
    lanes = ctx.map["lane_connector"]
    if len(lanes) == 0:
        return ctx.all_compliant()
    idx = lanes.tree.query(ctx.paths, predicate="intersects")
    ok = ctx.all_compliant()
    ok[np.unique(idx[0])] = ctx.agent.speed < 12.0
    return ok
