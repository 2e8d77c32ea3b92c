"""The rich progress bar every long `pipeline` job shows: description, bar, n/total <unit>, times."""

from __future__ import annotations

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
    )
