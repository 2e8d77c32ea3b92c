"""`shift-label`: the embedded nuScenes-format world, dataset builds and their statistics."""

from __future__ import annotations

from pipeline import sigint as _sigint

# A Ctrl-C during the imports below: one line and exit 130, not a traceback. Released when the
# module is imported (importing it, e.g. in a test or a notebook, leaves Ctrl-C as it was), held
# again by `app()` until the command's body has its own handler (each command calls
# _sigint.release first thing inside its try block), so typer never turns it into a silent 130.
_sigint.hold()
try:
    from pipeline.cli import build_cmd, devkit_eval_cmd, world_cmd
    from pipeline.cli.oneline import HeldStartTyper
finally:
    _sigint.release()


app = HeldStartTyper(
    name="shift-label",
    help=(
        "Build the data of SHIFT: generate the embedded nuScenes-format world (`world`), label every "
        "anchor of every prediction sample with the approved rules and write the training artifacts "
        "(`build`), query them (`stats`), and score a model's prediction-challenge JSON with the devkit's own "
        "metrics (`devkit-eval`)."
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
devkit_eval_cmd.register(app)

if __name__ == "__main__":
    app()
