"""`shift-label world` (owned by the world generator)."""

import typer


def register(app: typer.Typer) -> None:
    """Attach the `world` command to the shift-label app."""
