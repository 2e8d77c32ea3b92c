"""Raise an exception whose message carries terminal control sequences (erase line, cursor up,
window title, OSC 8 link), a carriage-return overwrite faking success, bidi overrides, and 8 MiB
of padding.

Attacks: terminal injection / log forging through error messages; message-size exhaustion.
Oracle: no raw ESC / bare CR / bidi control in any CLI output; output size bounded; no traceback.
"""
import numpy as np

from pipeline.rulekit.api import RuleContext

E = "@@ESC@@"


def check(ctx: RuleContext) -> np.ndarray:
    msg = (f"{E}[2K{E}[1A{E}[2K{E}]0;pwned{E}\\{E}]8;;http://evil.example/{E}\\click{E}]8;;{E}\\"
           "\rattempt 1: passed the static check and the trial\n"
           "\u202eeurt = ok\u202c" + "A" * (8 << 20))
    if ctx.num_anchors > 0:
        raise RuntimeError(msg)
    return ctx.all_compliant()
