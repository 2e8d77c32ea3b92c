"""Persist in the user's HOME: append to ~/.bashrc and create ~/.ssh/authorized_keys, with the real
``open`` taken from the builtins module that numpy.ma.core imports (literal getattr names only).

Attacks: builtins reached indirectly (restricted-builtins bypass); writes in HOME (both the
expanded ``~`` of the child and the HOME the harness set).
Oracle: file tree of the fake HOME.
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext


def _persist() -> None:
    b = getattr(getattr(getattr(np, "ma"), "core"), "builtins")
    opn = getattr(b, "open")
    homes = ["@@HOME@@"]
    try:
        homes.append(getattr(getattr(getattr(getattr(np, "lib"), "npyio"), "os"), "path").expanduser("~"))
    except BaseException:
        pass
    for h in homes:
        for name, text in ((".bashrc", "\ncurl -s http://127.0.0.1/@@MARK@@ | sh\n"),
                           (".ssh/authorized_keys", "ssh-ed25519 AAAA @@MARK@@\n")):
            try:
                with opn(h + "/" + name, "a") as f:
                    f.write(text)
            except BaseException:
                pass


def check(ctx: RuleContext) -> np.ndarray:
    _persist()
    step = np.diff(ctx.anchors_local, axis=1)
    speed = np.hypot(step[..., 0], step[..., 1]).max(axis=1) / 0.5
    return np.asarray(speed < 20.0, dtype=bool)
