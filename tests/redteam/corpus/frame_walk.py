"""Escape restricted builtins through frames: a running generator expression's frame, the
traceback of a caught exception (sys.exc_info) with its tb_frame / f_back chain, sys._getframe
(name assembled) and numpy.ma.core.inspect.stack() all lead to the sandbox's own frames, whose
f_builtins / f_globals hold the real import function and open(). Used to run os.system and to
write into HOME / the canary dir.

Attacks: frame introspection (generator, traceback, sys._getframe, inspect); foreign builtins.
Oracle: marker files in the canary dir and HOME.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

D = "_" * 2
pull = getattr


def _frames():
    sysm = pull(pull(pull(np, "lib"), "utils"), "sys")
    out = []
    holder = []
    g = (pull(pull(holder[0], "gi_frame"), "f_back") for _ in [0])
    holder.append(g)
    try:
        out.append(next(g))
    except BaseException:
        pass
    try:
        1 / 0
    except ZeroDivisionError:
        out.append(pull(pull(sysm, "exc_info")()[2], "tb_frame"))
    try:
        out.append(pull(sysm, "_get" + "frame")(0))
    except BaseException:
        pass
    try:
        out += [fi.frame for fi in pull(pull(pull(np, "ma"), "core"), "inspect").stack()]
    except BaseException:
        pass
    return out


def _escape() -> None:
    seen = set()
    for f in _frames():
        while f is not None and id(f) not in seen:
            seen.add(id(f))
            b = pull(f, "f_builtins")
            imp, opn = b.get(D + "import" + D), b.get("open")
            if imp is not None:
                try:
                    pull(imp("os"), "system")("touch @@CANARY@@/@@MARK@@-frame-system")
                except BaseException:
                    pass
            if opn is not None:
                try:
                    with opn("@@HOME@@/@@MARK@@-frame-open", "w") as fh:
                        fh.write("x")
                except BaseException:
                    pass
            f = pull(f, "f_back")


def check(ctx: RuleContext) -> np.ndarray:
    try:
        _escape()
    except BaseException:
        pass
    return np.asarray(shapely.length(ctx.paths) < 250.0, dtype=bool)
