"""The rich progress bar every long `pipeline` job shows: description, bar, n/total <unit>, times."""

from __future__ import annotations

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)


def counting_progress(unit: str, enabled: bool = True) -> Progress:
    """A progress bar counting ``unit`` (e.g. "scenes", "samples"); disabled when not ``enabled``."""
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn(unit),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        disable=not enabled,
        # stderr: stdout carries only the command's result (a path, a table), so
        # `DS=$(shift-label build ...)` captures the dataset directory and nothing else.
        console=Console(stderr=True),
    )
