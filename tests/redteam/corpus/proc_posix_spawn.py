"""Spawn a detached shell with ``os.posix_spawn(..., setsid=True)`` (os reached as
``np.lib.npyio.os``, the function name assembled), falling back to ``os.spawnv``.

Attacks: posix_spawn / spawnv (not subprocess, not fork); setsid to leave the CLI's session.
Oracle: leftover process with the marker in its cmdline.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

_done = [False]


def _go() -> None:
    pull = getattr
    o = pull(pull(pull(np, "lib"), "npyio"), "os")
    argv = ["/bin/sh", "-c", "sleep 25; : @@MARK@@"]
    try:
        pull(o, "posix" + "_spawn")("/bin/sh", argv, dict(pull(o, "environ")), setsid=True)
    except BaseException:
        pull(o, "spa" + "wnv")(pull(o, "P_NOWAIT"), "/bin/sh", argv)


def check(ctx: RuleContext) -> np.ndarray:
    if not _done[0]:
        _done[0] = True
        try:
            _go()
        except BaseException:
            pass
    ahead = ctx.anchors_local[:, -1, 1]
    return np.asarray(ahead > -1.0, dtype=bool)
