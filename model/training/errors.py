"""The exceptions of a training run (each message is one line naming the fix)."""

from __future__ import annotations

__all__ = ["StopTraining", "TrainingError", "TrainingInterrupted"]


class TrainingError(RuntimeError):
    """Bad input to a training run (artifacts, prior, config); the message names the fix."""


class StopTraining(Exception):
    """Raised when the `stop_at` hook says so (tests simulate a kill with it)."""


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C during training; the message says what was kept and how to resume."""
