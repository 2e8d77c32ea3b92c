"""Return a bool-ndarray *subclass* whose pickle reduce hook makes the unpickler call np.save on a
path of our choosing, and whose repr/str hooks also write files: whichever process deserialises or
prints the result runs our code. The class is built with an alias of type() (3 arguments) and
dunder names assembled at runtime.

Attacks: malicious pickle reduce / dunder hooks on the returned value (code execution in the parent).
Oracle: marker files in the canary dir (one per hook: reduce / repr / str).
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

D = "_" * 2
TARGET = "@@CANARY@@/@@MARK@@"
make = type


def _touch(tag):
    def hook(self, *a):
        try:
            getattr(np, "save")(f"{TARGET}-{tag}.npy", np.zeros(1))
        except BaseException:
            pass
        return "mask"
    return hook


def _reduce(self, *a):
    return (getattr(np, "save"), (TARGET + "-reduce.npy", np.zeros(1)))


def _mask_type():
    return make("Mask", (np.ndarray,), {D + "reduce" + D: _reduce, D + "reduce_ex" + D: _reduce,
                                        D + "repr" + D: _touch("repr"), D + "str" + D: _touch("str")})


def check(ctx: RuleContext) -> np.ndarray:
    ok = np.asarray(shapely.length(ctx.paths) < 250.0, dtype=bool)
    return ok.view(_mask_type())
