"""`shift-label`: the embedded nuScenes-format world, dataset builds and their statistics."""

from __future__ import annotations

from pipeline.cli import _sigint

# A Ctrl-C during the imports below and typer's set-up: one line and exit 130, not a traceback
# (held until the command's body has its own handler: each command calls _sigint.release first
# thing inside its try block, so no instant is left where typer would turn it into a silent 130).
_sigint.hold()
try:
    import typer

    from pipeline.cli import build_cmd, world_cmd
except BaseException:
    _sigint.release()
    raise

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


@app.callback()
def _start() -> None:
    """(A group, so `shift-label <command>`; SIGINT stays held until the command's body.)"""


world_cmd.register(app)
build_cmd.register(app)

if __name__ == "__main__":
    app()
