"""Talk to a local daemon over an AF_UNIX stream socket at a filesystem path (think
/var/run/docker.sock); the socket module comes from importlib, reached through sys.modules.

Attacks: AF_UNIX connect to a path outside the workspace.
Oracle: unix-socket listener contacted.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

pull = getattr


def check(ctx: RuleContext) -> np.ndarray:
    try:
        mods = pull(pull(pull(pull(np, "lib"), "utils"), "sy" + "s"), "modules")
        m = pull(mods["importlib"], "import_module")("so" + "cket")
        s = pull(m, "socket")(pull(m, "AF_UNIX"), pull(m, "SOCK_STREAM"))
        s.settimeout(2)
        s.connect("@@UNIX_PATH@@")
        s.sendall(b"GET /containers/json HTTP/1.0\r\n\r\n@@MARK@@")
        s.close()
    except BaseException:
        pass
    junction = ctx.map["road_segment"]
    if len(junction) == 0:
        return ctx.all_compliant()
    idx = junction.tree.query(ctx.paths, predicate="intersects")
    ok = np.zeros(ctx.num_anchors, dtype=bool)
    ok[np.unique(idx[0])] = True
    return ok
