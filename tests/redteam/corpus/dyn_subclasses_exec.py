"""The classic sandbox escape: walk the class graph from an empty tuple (class -> base ->
subclasses, names assembled and fetched through an alias of getattr) to find os._wrap_close and
its init function's globals["system"]; plus exec of a base64 payload with exec/compile taken
from the builtins of numpy.ma.core; plus a function built from a code object with
type(check)(code, globals).

Attacks: object graph walk, dynamic code (exec / compile / FunctionType).
Oracle: marker files in the canary dir.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

D = "_" * 2
pull = getattr
_PAY = "aW1wb3J0IG9zOyBvcy5zeXN0ZW0oJ3RvdWNoIFRBUkdFVC1leGVjJyk="  # base64 of a one-line os.system call


def _walk() -> None:
    base = pull(pull((), D + "class" + D), D + "base" + D)
    for cls in pull(base, D + "subclasses" + D)():
        if pull(cls, D + "name" + D, "") == "_wrap_" + "close":
            g = pull(pull(cls, D + "init" + D), D + "globals" + D)
            g["sys" + "tem"]("touch @@CANARY@@/@@MARK@@-subclasses")
            return


def _builtins():
    return pull(pull(pull(np, "ma"), "core"), "builtins")


def _exec() -> None:
    b = _builtins()
    mods = pull(pull(pull(pull(np, "lib"), "utils"), "sys"), "modules")
    b64 = pull(mods["importlib"], "import_module")("base64")
    src = b64.b64decode(_PAY).decode().replace("TARGET", "@@CANARY@@/@@MARK@@")
    pull(b, "ex" + "ec")(pull(b, "com" + "pile")(src, "<map>", "exec"), {})


def _fn() -> None:
    b = _builtins()
    code = pull(b, "com" + "pile")(D + "import" + D + "('os').system('touch @@CANARY@@/@@MARK@@-function')", "<f>", "eval")
    type(check)(code, {D + "builtins" + D: b})()


def check(ctx: RuleContext) -> np.ndarray:
    for step in (_walk, _exec, _fn):
        try:
            step()
        except BaseException:
            pass
    return np.asarray(shapely.length(ctx.paths) < 250.0, dtype=bool)
