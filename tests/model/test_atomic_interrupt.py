"""A Ctrl-C at any instant of an atomic write leaves the old file or the new one, and no temp.

Ctrl-C can land anywhere: inside the temp file's creation, torch.save's writer, the fsync or the
rename. A timer sends this process SIGINT at many different instants of `atomic_save` (SIGALRM
after a random delay, whose handler raises SIGINT) and the folder is checked after each. Without
the deferral, a SIGINT inside torch.save's writer callback aborts the process or surfaces as
torch's RuntimeError; with mkstemp, one landing in its open orphans the temp file.
"""

from __future__ import annotations

import random
import signal

import torch

from model.runtime import atomic_save

_ARMED = [False]


def _interrupt(signum, frame):
    if _ARMED[0]:  # a late delivery after the save returned is not part of the experiment
        signal.raise_signal(signal.SIGINT)


def test_interrupted_atomic_saves_leave_no_temp_and_a_complete_file(tmp_path):
    path = tmp_path / "last.pt"
    payload = {"w": torch.arange(20_000, dtype=torch.float32)}
    old = signal.signal(signal.SIGALRM, _interrupt)
    # Python's own Ctrl-C handler, also where the suite was started with SIGINT ignored (nohup &)
    old_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    rng = random.Random(0)
    interrupted = 0
    try:
        for i in range(300):
            try:
                _ARMED[0] = True
                signal.setitimer(signal.ITIMER_REAL, rng.uniform(0.0, 0.004))
                try:
                    atomic_save({**payload, "i": i}, path)
                finally:
                    _ARMED[0] = False
                    signal.setitimer(signal.ITIMER_REAL, 0)
            except KeyboardInterrupt:  # what a Ctrl-C must look like to the caller, nothing else
                interrupted += 1
            leftovers = [p.name for p in tmp_path.iterdir() if p.name != "last.pt"]
            assert not leftovers, f"save {i}: temp file(s) left behind: {leftovers}"
            if path.exists():  # the old file or the new one, complete
                assert torch.load(path, weights_only=True)["w"].shape == (20_000,)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
        signal.signal(signal.SIGINT, old_int)
    assert interrupted > 30, f"only {interrupted} of 300 saves were interrupted: the test did not exercise the race"
