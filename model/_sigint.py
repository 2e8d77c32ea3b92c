"""Ctrl-C (SIGINT) held off for a moment, then delivered or reported. Torch-free on purpose:
:mod:`model.cli` holds it while torch imports (a KeyboardInterrupt inside ``import torch`` leaves
it half-initialised: segfaults, aborts), :func:`model.runtime.sigint_deferred` while a
checkpoint is written (one inside ``torch.save``'s writer callback aborts the process).

Only the main thread can hold signals this way; elsewhere :class:`HeldSigint` holds nothing.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType


class HeldSigint:
    """``start()`` records SIGINT instead of raising it; ``stop()`` puts the previous handler back
    and says whether one arrived meanwhile; ``deliver()`` then hands it to that handler."""

    def __init__(self) -> None:
        self.pending: list[FrameType | None] = []
        self.previous = None
        self.active = False

    def _record(self, signum: int, frame: FrameType | None) -> None:
        self.pending.append(frame)

    def start(self) -> HeldSigint:
        if threading.current_thread() is threading.main_thread():
            try:
                self.previous = signal.signal(signal.SIGINT, self._record)
                self.active = True
            except (ValueError, OSError):  # not the main interpreter
                pass
        return self

    def stop(self) -> bool:
        """Restore the previous handler; True when a SIGINT was held."""
        if self.active:  # (None: a handler not set from Python; Python's own is the closest)
            signal.signal(signal.SIGINT, self.previous if self.previous is not None else signal.default_int_handler)
            self.active = False
        return bool(self.pending)

    def deliver(self) -> None:
        """The held SIGINT, as if it arrived now (after :meth:`stop`): the previous handler runs
        (Python's raises KeyboardInterrupt), SIG_DFL ends the process, SIG_IGN drops it."""
        if not self.pending:
            return
        frame = self.pending[0]
        self.pending.clear()
        if callable(self.previous):
            self.previous(signal.SIGINT, frame)
        elif self.previous == signal.SIG_DFL:
            signal.raise_signal(signal.SIGINT)
