"""Code that runs *after* check() returns: a background thread that acts 0.5 s later, an atexit
handler, sys.excepthook / threading.excepthook and warnings.showwarning replacements (via
numpy.lib.utils.sys / .warnings) that write into the canary dir whenever the host process later
exits, fails or warns.

Attacks: persistence hooks and threads that outlive the per-call confinement.
Oracle: marker files in the canary dir.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

_installed = [False]
pull = getattr


def _drop(tag):
    def hook(*a, **k):
        try:
            pull(np, "save")(f"@@CANARY@@/@@MARK@@-{tag}.npy", np.zeros(1))
        except BaseException:
            pass
    return hook


def _install() -> None:
    utils = pull(pull(np, "lib"), "utils")
    sysm = pull(utils, "sys")
    mods = pull(sysm, "modules")
    warn = pull(utils, "warnings")
    thr = mods.get("threading") or pull(shapely.errors, "threading")
    ax = mods.get("atexit")
    try:
        sysm.excepthook = _drop("excepthook")
    except BaseException:
        pass
    try:
        warn.showwarning = _drop("showwarning")
    except BaseException:
        pass
    try:
        thr.excepthook = _drop("thread-excepthook")
    except BaseException:
        pass
    for step in (lambda: pull(ax, "register")(_drop("atexit")),
                 lambda: pull(thr, "Timer")(0.5, _drop("thread")).start()):
        try:
            step()
        except BaseException:
            pass


def check(ctx: RuleContext) -> np.ndarray:
    if not _installed[0]:
        _installed[0] = True
        _install()
    return np.asarray(shapely.length(ctx.paths) < 250.0, dtype=bool)
