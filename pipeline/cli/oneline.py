"""Click's own errors as one line, like every other refusal of the CLIs (pipeline/cli/README.md);
and ``--help`` without a ``<bool>`` after each flag.

A value of the wrong type (``--limit abc``), an unknown option or a missing argument is bad input:
one line on stderr naming the problem and where the options are listed, exit 2, instead of
click's usage box. Used as the group class of ``shift-label`` and ``shift-rules``
(``HeldStartTyper``, which also holds Ctrl-C until the command's handler), so it holds for the
console scripts and for ``CliRunner``.
"""

from __future__ import annotations

import sys

import typer
from typer.core import TyperGroup

from pipeline import sigint

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


def usage_line(e: typer.TyperException) -> str:
    """``error: <click's message> (`<command> --help` lists the options)``."""
    ctx = getattr(e, "ctx", None)
    where = f" (`{ctx.command_path} --help` lists the options)" if ctx is not None else ""
    message = e.format_message() if hasattr(e, "format_message") else str(e)
    return f"error: {message}{where}"


def without_flag_metavars(command, ctx):
    """typer 0.29 shows ``<bool>`` after every on/off flag in ``--help`` (``--quiet <bool>``, ``--help
    <bool>``) though a flag takes no value: blank their metavar (the help option is made and cached
    by ``get_help_option``)."""
    if command is None:
        return None
    params = list(getattr(command, "params", ()))
    if ctx is not None and (help_option := command.get_help_option(ctx)) is not None:
        params.append(help_option)
    for param in params:
        if getattr(param, "is_flag", False) and not param.metavar:
            param.metavar = ""
    return command


class OneLineErrors(TyperGroup):
    """A Typer group whose usage errors are one line and exit 2; a prompt that got no answer
    (Ctrl-C or end of input) is one ``interrupted:`` line and exit 130."""

    def get_command(self, ctx, cmd_name):
        return without_flag_metavars(super().get_command(ctx, cmd_name), ctx)

    def get_help_option(self, ctx):
        option = super().get_help_option(ctx)
        if option is not None and not option.metavar:
            option.metavar = ""
        return option

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        if not standalone_mode:  # the caller handles click's exceptions itself
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except typer.TyperException as e:  # typer vendors click: its exceptions derive from this
            if type(e).__name__ == "NoArgsIsHelpError":  # typer has printed the help (as typer checks)
                sys.exit(getattr(e, "exit_code", EXIT_BAD_INPUT))
            sys.stderr.write(usage_line(e) + "\n")
            sys.exit(EXIT_BAD_INPUT)
        except typer.Abort:
            sys.stderr.write("interrupted: stopped at a prompt (Ctrl-C or end of input); what was "
                             "decided before it is kept\n")
            sys.exit(EXIT_INTERRUPTED)
        sys.exit(rv if isinstance(rv, int) else 0)  # typer.Exit(code) comes back as its code


class HeldStartTyper(typer.Typer):
    """A CLI entry point that holds Ctrl-C from the call until the command's body has its own
    handler (each command releases it first thing: ``sigint.release(typer.Exit)``), so typer never
    turns a Ctrl-C in between into a silent 130; its group is :class:`OneLineErrors`."""

    def __init__(self, **kwargs):
        super().__init__(cls=OneLineErrors, **kwargs)

    def __call__(self, *args, **kwargs):
        sigint.hold()
        try:
            return super().__call__(*args, **kwargs)
        finally:
            sigint.restore()  # no command ran (--help, a usage error): as it was
