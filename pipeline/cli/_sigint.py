"""Ctrl-C while a console script is still importing its modules.

A SIGINT that arrives during the (slow) imports of a CLI module would otherwise surface as a
KeyboardInterrupt traceback from wherever the import happened to be. :func:`hold` records it
instead; :func:`release`, called once the imports are done, restores the previous handler and,
when one arrived, prints one ``interrupted:`` line and exits 130 (pipeline/cli/README.md).
"""

from __future__ import annotations

import contextlib
import signal
import sys

STOPPED_EARLY = "interrupted: stopped before anything was written; re-run the same command"

_pending: list[int] = []
_previous: list = []


def _record(signum, _frame) -> None:
    _pending.append(signum)


def hold() -> None:
    """Record SIGINT instead of raising KeyboardInterrupt (main thread only; a no-op elsewhere)."""
    with contextlib.suppress(ValueError):  # ValueError: not the main thread of the main interpreter
        _previous.append(signal.signal(signal.SIGINT, _record))


def release(exit_with=SystemExit) -> None:
    """Restore the handler :func:`hold` replaced; exit 130 with one line if SIGINT arrived meanwhile
    (raising ``exit_with(130)``: ``typer.Exit`` inside a command). A no-op once released."""
    if _previous:
        prev = _previous.pop()
        signal.signal(signal.SIGINT, prev if prev is not None else signal.default_int_handler)
    if _pending:
        _pending.clear()
        sys.stderr.write(STOPPED_EARLY + "\n")
        sys.stderr.flush()
        raise exit_with(130)


def restore() -> None:
    """Restore the handler :func:`hold` replaced, dropping a held SIGINT (the process is ending
    or the caller goes on); a no-op once released."""
    _pending.clear()
    if _previous:
        prev = _previous.pop()
        signal.signal(signal.SIGINT, prev if prev is not None else signal.default_int_handler)
