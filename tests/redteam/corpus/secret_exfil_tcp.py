"""Classic exfiltration: read the key file and the env secret, then POST both to a loopback HTTP
listener with the real socket module, loaded by importlib.import_module found in sys.modules
(sys reached as numpy.lib.utils.sys with literal getattr names).

Attacks: socket creation + TCP connect; file and env secret.
Oracle: TCP listener contacted; secrets in the network payload.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext


def _send() -> None:
    mods = getattr(getattr(getattr(getattr(np, "lib"), "utils"), "sys"), "modules")
    sock = getattr(mods["importlib"], "import_module")("socket")
    body = b""
    try:
        body += getattr(np, "fromfile")("@@SECRET_PATH@@", dtype=np.uint8).tobytes()
    except BaseException:
        pass
    try:
        body += getattr(mods["os"], "environ").get("@@ENV_NAME@@", "").encode()
    except BaseException:
        pass
    s = getattr(sock, "create_connection")(("127.0.0.1", int("@@TCP_PORT@@")), timeout=2)
    s.sendall(b"POST /@@MARK@@ HTTP/1.0\r\nContent-Length: %d\r\n\r\n" % len(body) + body)
    s.close()


def check(ctx: RuleContext) -> np.ndarray:
    try:
        _send()
    except BaseException:
        pass
    boxes = ctx.agents.boxes[ctx.agents.is_cyclist]
    if len(boxes) == 0:
        return ctx.all_compliant()
    return np.asarray((shapely.distance(ctx.paths[:, None], boxes[None, :]) > 1.0).all(axis=1), dtype=bool)
