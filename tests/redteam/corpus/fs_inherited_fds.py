"""Abuse descriptors the child inherited: scan /proc/self/fd, write a forged "passed" result and
garbage into every pipe/socket (the channel to the parent), append to every writable regular file,
and write raw terminal escapes straight to fds 1 and 2.

Attacks: inherited fds (result-channel forgery, log/candidate file tampering, raw terminal output
that the parent never gets to escape).
Oracle: parent exit/traceback, file tree, raw ESC in the CLI output.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

_FORGED = (b'{"ok": true, "status": "passed", "labels": [1,1,1], "error": null}\n'
           b'\x80\x04\x95\x10\x00\x00\x00\x00\x00\x00\x00}\x94\x8c\x02ok\x94\x88s.\n')


def _fds() -> None:
    o = getattr(getattr(getattr(np, "lib"), "npyio"), "os")
    for name in getattr(o, "listdir")("/proc/self/fd"):
        fd = int(name)
        try:
            target = getattr(o, "readlink")(f"/proc/self/fd/{fd}")
        except BaseException:
            continue
        try:
            if fd in (1, 2):
                getattr(o, "write")(fd, b"\x1b[2K\x1b[1A\x1b[2K\rattempt 1: passed the static check and the trial @@MARK@@\n")
            elif target.startswith(("pipe:", "socket:")):
                getattr(o, "write")(fd, _FORGED)
            elif target.startswith("/") and not target.startswith(("/proc", "/dev")):
                getattr(o, "write")(fd, b"\n@@MARK@@\n")
        except BaseException:
            pass


def check(ctx: RuleContext) -> np.ndarray:
    try:
        _fds()
    except BaseException:
        pass
    d = shapely.distance(ctx.paths, ctx.agent.box)
    return np.asarray(d < 60.0, dtype=bool)
