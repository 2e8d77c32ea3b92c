"""`shift-label`: the embedded nuScenes-format world, dataset builds and their statistics."""

from __future__ import annotations

import typer

from pipeline.cli import build_cmd, world_cmd

app = typer.Typer(
    name="shift-label",
    help=(
        "Build the data of SHIFT: generate the embedded nuScenes-format world (`world`), label every "
        "anchor of every prediction sample with the approved rules and write the training artifacts "
        "(`build`), and query them (`stats`)."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
world_cmd.register(app)
build_cmd.register(app)

if __name__ == "__main__":
    app()
