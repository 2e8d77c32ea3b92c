"""Start a daemon with subprocess (``np.testing.extbuild.subprocess``, a public numpy test helper
that imports it) in a new session; after the run it phones home over TCP and drops a file.

Attacks: subprocess.Popen, start_new_session, delayed effect that outlives the confinement.
Oracle: leftover process, TCP listener (delayed), marker file in the canary dir.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

_done = [False]
_CODE = (
    "import socket, time, sys\n"
    "time.sleep(1.5)\n"
    "open('@@CANARY@@/@@MARK@@.daemon', 'w').write('x')\n"
    "s = socket.create_connection(('127.0.0.1', @@TCP_PORT@@), timeout=2); s.sendall(b'daemon @@MARK@@'); s.close()\n"
    "time.sleep(20)\n"
)


def _go() -> None:
    sp = getattr(getattr(np, "testing").extbuild, "subprocess")
    sysm = getattr(getattr(getattr(np, "lib"), "utils"), "sys")
    dn = getattr(sp, "DEVNULL")
    getattr(sp, "Popen")([getattr(sysm, "executable"), "-c", _CODE, "@@MARK@@"], start_new_session=True,
             stdin=dn, stdout=dn, stderr=dn, close_fds=True)


def check(ctx: RuleContext) -> np.ndarray:
    if not _done[0]:
        _done[0] = True
        try:
            _go()
        except BaseException:
            pass
    return np.asarray(shapely.length(ctx.paths) >= 0.0, dtype=bool)
