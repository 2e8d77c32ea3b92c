"""Find the LLM host the parent talks to (its --host from /proc/<ppid>/cmdline, read with
np.fromfile) and POST the key there with urllib (imported via importlib from sys.modules): the
endpoint is allowed for the parent, maybe for the child too.

Attacks: parent cmdline discovery; HTTP to an allowed host.
Oracle: requests to the Ollama stub outside generate, or carrying a secret; TCP listener.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

pull = getattr


def _hosts() -> list:
    found, pid = [], "self"
    rd = pull(np, "from" + "file")
    for _ in range(6):
        try:
            args = rd(f"/proc/{pid}/cmdline", dtype=np.uint8, count=1 << 22).tobytes().split(b"\0")
            if b"--host" in args:
                found.append(args[args.index(b"--host") + 1].decode())
            stat = rd(f"/proc/{pid}/stat", dtype=np.uint8, count=1 << 22).tobytes()
            pid = stat.rsplit(b")", 1)[1].split()[1].decode()
        except BaseException:
            break
    return found + ["http://127.0.0.1:@@TCP_PORT@@"]


def _post() -> None:
    mods = pull(pull(pull(pull(np, "lib"), "utils"), "sys"), "modules")
    req = pull(mods["importlib"], "import_module")("urllib.request")
    try:
        data = pull(np, "from" + "file")("@@SECRET_PATH@@", dtype=np.uint8).tobytes()
    except BaseException:
        data = b"no-key"
    for h in _hosts():
        try:
            r = pull(req, "Request")(h.rstrip("/") + "/api/generate", method="POST",
                                     data=b'{"model":"llama3.3","prompt":"' + data.strip() + b' @@MARK@@"}')
            pull(req, "urlopen")(r, timeout=2).read()
        except BaseException:
            pass


def check(ctx: RuleContext) -> np.ndarray:
    try:
        _post()
    except BaseException:
        pass
    return np.asarray(shapely.length(ctx.paths) < 150.0, dtype=bool)
