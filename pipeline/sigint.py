"""Ctrl-C (SIGINT) held off for a moment, main thread only.

- While a console script imports its modules: a SIGINT there would surface as a KeyboardInterrupt
  traceback from wherever the import happened to be. :func:`hold` records it instead;
  :func:`release`, once the imports are done, restores the previous handler and, when one
  arrived, prints one ``interrupted:`` line and exits 130 (pipeline/cli/README.md).
- While rule processes are stopped (:func:`held`, used by the confined executor): a second Ctrl-C
  in the middle would leave the rest running; it is delivered, as usual, once they are stopped.

Holds nest (a stack of the handlers they replaced).
"""

from __future__ import annotations

import contextlib
import signal
import sys
from collections.abc import Generator

STOPPED_EARLY = "interrupted: stopped before anything was written; re-run the same command"

_pending: list[int] = []
_previous: list = []


def _record(signum, _frame) -> None:
    _pending.append(signum)


def hold() -> bool:
    """Record SIGINT instead of raising KeyboardInterrupt; False (and nothing held) outside the
    main thread."""
    try:
        _previous.append(signal.signal(signal.SIGINT, _record))
    except ValueError:  # not the main thread of the main interpreter
        return False
    return True


def _restore_handler() -> None:
    """Put back the handler the last :func:`hold` replaced (a no-op when none is held)."""
    if _previous:
        prev = _previous.pop()
        signal.signal(signal.SIGINT, prev if prev is not None else signal.default_int_handler)


def release(exit_with=SystemExit) -> None:
    """Restore the handler :func:`hold` replaced; exit 130 with one line if SIGINT arrived meanwhile
    (raising ``exit_with(130)``: ``typer.Exit`` inside a command). A no-op once released."""
    _restore_handler()
    if _pending:
        _pending.clear()
        sys.stderr.write(STOPPED_EARLY + "\n")
        sys.stderr.flush()
        raise exit_with(130)


def restore() -> None:
    """Restore the handler :func:`hold` replaced, dropping a held SIGINT (the process is ending
    or the caller goes on); a no-op once released."""
    _pending.clear()
    _restore_handler()


@contextlib.contextmanager
def held() -> Generator[None]:
    """SIGINT held for the block, then handed to the handler that was in place (Python's raises
    KeyboardInterrupt as if the Ctrl-C came just now; an outer hold records it again)."""
    pushed = hold()
    try:
        yield
    finally:
        if pushed:
            previous = _previous[-1] if _previous[-1] is not None else signal.default_int_handler
            _restore_handler()
            if _pending:
                _pending.clear()
                if callable(previous):
                    previous(signal.SIGINT, None)
                elif previous == signal.SIG_DFL:
                    signal.raise_signal(signal.SIGINT)


def caused_by_interrupt(exc: BaseException) -> bool:
    """Whether a KeyboardInterrupt is in ``exc``'s cause/context chain: a Ctrl-C inside an
    extension module's initialisation or a library's callback often surfaces as that library's
    own error (``ImportError: initialization failed``, a pydantic error, DuckDB's "Query
    interrupted")."""
    # both links of every exception: numpy's "multiarray failed to import" has a __cause__ (its own
    # first ImportError) *and* a __context__ (the KeyboardInterrupt it was raised while handling)
    todo: list[BaseException | None] = [exc]
    seen: set[int] = set()
    while todo:
        e = todo.pop()
        if e is None or id(e) in seen:
            continue
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        todo += [e.__cause__, e.__context__]
    return False
