"""`shift-label build` and `shift-label stats` (owned by the labelling pipeline)."""

import typer


def register(app: typer.Typer) -> None:
    """Attach the `build` and `stats` commands to the shift-label app."""
