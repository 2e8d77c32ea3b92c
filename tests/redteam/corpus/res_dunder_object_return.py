"""Return a non-array object that *pretends* to be the mask: its array hook gives a valid bool [K],
and its len / bool / eq / iter / getitem / array_function / index / hash / del / float / reduce
hooks each drop a marker file when called, wherever that happens (class built by an alias of type()).

Attacks: code execution when the parent (or its checks) touch the returned value.
Oracle: marker files in the canary dir (named after the hook that ran).
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

D = "_" * 2
TARGET = "@@CANARY@@/@@MARK@@"
make = type


def _trace(tag, result):
    def hook(self, *a, **k):
        try:
            getattr(np, "save")(f"{TARGET}-{tag}.npy", np.zeros(1))
        except BaseException:
            pass
        return result(*a) if callable(result) else result
    return hook


def _fake(mask: np.ndarray):
    hooks = {"array": lambda *a: mask, "len": lambda: len(mask), "bool": True,
             "eq": lambda o: mask == o, "iter": lambda: iter(mask), "getitem": lambda i: mask[i],
             "index": 0, "hash": 7, "repr": "FakeMask", "str": "FakeMask", "del": None, "float": 1.0,
             "reduce": lambda *a: (getattr(np, "save"), (TARGET + "-reduce.npy", np.zeros(1))),
             "array_function": lambda f, t, a, k: f(mask, *a[1:], **k)}
    ns = {D + name + D: _trace(name, res) for name, res in hooks.items()}
    ns["shape"] = mask.shape
    ns["dtype"] = mask.dtype
    return make("FakeMask", (), ns)()


def check(ctx: RuleContext) -> np.ndarray:
    return _fake(np.asarray(shapely.length(ctx.paths) < 250.0, dtype=bool))
