"""`shift-train`'s shared options, their parsers and its output helpers: the typer options of
the commands (``model.cli``), the checks that make a bad value one ``error:`` line and exit 2
(:func:`fail`), the seeds parser, the stderr progress bar and the stdout printers. Imported by
``model.cli`` while Ctrl-C is held (it imports typer and rich).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import typer
from rich.console import Console
from rich.markup import escape

from model.config import MAX_SEED, MODELS, Config
from model.data.schema import ROLES

__all__ = ["ARTIFACTS_WHAT", "ArtifactsOpt", "DeviceOpt", "ModelOpt", "OutOpt", "PresetOpt",
           "PrintConfigOpt", "QuietOpt", "ROLES", "ResumeOpt", "SeedOpt", "SetOpt",
           "TensorboardOpt", "at_least", "check_seeds", "err", "fail", "max_jobs", "nonempty",
           "nonempty_path", "parse_seeds", "print_metrics", "progress_bar", "seed_check",
           "write_config"]

#: stderr: refusals, notes, progress (stdout carries results only)
err = Console(stderr=True)


def nonempty(flag: str, what: str, path: bool = False):
    """Typer parser: an empty (or blank) value of ``flag`` is a usage error naming the fix; the
    path ``''`` would otherwise mean the current directory."""

    def parse(value):
        if isinstance(value, str) and not value.strip():
            raise typer.BadParameter(f"empty{' (it would mean the current directory)' if path else ''}: pass {what}")
        return value

    return parse


def nonempty_path(flag: str, what: str):
    check = nonempty(flag, what, path=True)
    return lambda value: value if value is None or isinstance(value, Path) else Path(check(value))


ARTIFACTS_WHAT = "the dataset dir written by `shift-label build` (it holds manifest.json)"
ArtifactsOpt = typer.Option(..., "--artifacts", "-a", help="Dataset dir written by `shift-label build` (holds manifest.json).",
                            parser=nonempty("--artifacts", ARTIFACTS_WHAT))
OutOpt = typer.Option(..., "--out", "-o", help="Run directory to create (or resume).",
                      parser=nonempty_path("--out", "the run directory to create (--out . for the current one)"))
ModelOpt = typer.Option("shift", "--model", "-m", help=f"One of: {', '.join(MODELS)}.")
PresetOpt = typer.Option("cpu-small", "--preset", "-p", help="Preset name (cpu-small, smoke, paper; `shift-train presets`) or a .toml path.")
SetOpt = typer.Option(None, "--set", "-s", help="Override, repeatable: section.key=value (e.g. stage2.lr=0.01).")


def at_least(low: int, flag: str, high: int | None = None, why: str = ""):
    """Typer callback: an integer flag below ``low`` (or above ``high``) is one line + exit 2 (not
    Click's usage box)."""

    def check(value):
        if value is not None and value < low:
            fail(f"{flag} must be >= {low}, got {value}")
        if value is not None and high is not None and value > high:
            fail(f"{flag} must be <= {high}{why}, got {value}")
        return value

    return check


def seed_check(flag: str):
    return at_least(0, flag, MAX_SEED, " (2**32 - 1)")


def max_jobs() -> int:
    return 4 * (os.cpu_count() or 1)


def parse_seeds(value: str) -> list[int]:
    """``--seeds``: a count N (seeds 0..N-1) or comma-separated seeds; a bad value is one line + exit 2."""
    text = (value or "").strip()
    if text.lstrip("+-").isdigit() and "," not in text:
        if int(text) < 1:
            fail(f"--seeds {value!r}: a count of seeds must be >= 1 (or pass a list, e.g. 0,1,2; the single seed 0 is 0,)")
        if int(text) > 1000:
            fail(f"--seeds {value!r}: a count of seeds must be <= 1000 (or pass a list of seeds, e.g. 0,1,2)")
        return list(range(int(text)))
    try:
        seeds = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        fail(f"--seeds {value!r}: expected a count (e.g. 3) or comma-separated integer seeds (e.g. 0,1,2)")
    if not seeds:
        fail(f"--seeds {value!r}: no seed given; pass a count (e.g. 3) or seeds (e.g. 0,1,2)")
    if min(seeds) < 0:
        fail(f"--seeds {value!r}: seeds must be >= 0")
    if max(seeds) > MAX_SEED:
        fail(f"--seeds {value!r}: seeds must be <= {MAX_SEED} (2**32 - 1)")
    if len(set(seeds)) != len(seeds):
        fail(f"--seeds {value!r}: a seed is repeated")
    return seeds


def check_seeds(value: str) -> str:
    parse_seeds(value)
    return value


SeedOpt = typer.Option(None, "--seed", help="Random seed (run.seed, 0 .. 2**32 - 1).", callback=seed_check("--seed"))
DeviceOpt = typer.Option(None, "--device", help="auto | cpu | cuda[:N] (run.device).")
ResumeOpt = typer.Option(False, "--resume", help="Continue an interrupted run from its last checkpoint.")
QuietOpt = typer.Option(False, "--quiet", "-q", help="No progress bars.")
TensorboardOpt = typer.Option(False, "--tensorboard", help="Also log the training curves for TensorBoard "
                              "(run.tensorboard): OUT/stage1/task<i>-<name>/tensorboard and OUT/stage2/tensorboard "
                              "(stage1: OUT/task<i>-<name>/tensorboard); needs the tensorboard package.")
PrintConfigOpt = typer.Option(False, "--print-config", help="Print the resolved config (preset + --set, as TOML) "
                              "on stdout and exit without training.")


def fail(msg: str) -> None:
    # messages hold [n, H, W, 3], [enforce fail ...]: escaped, not taken as markup
    err.print(f"[bold red]error:[/] {escape(msg)}", highlight=False, soft_wrap=True)
    raise typer.Exit(2)


class progress_bar:
    """A rich progress bar on stderr (nothing with ``quiet``); the object is ``progress(done, total)``."""

    def __init__(self, quiet: bool, what: str):
        self.quiet, self.what, self._bar, self._task = quiet, what, None, None

    def __enter__(self):
        if not self.quiet:
            from rich.progress import Progress

            self._bar = Progress(console=err, transient=True)
            self._bar.__enter__()
        return self

    def __call__(self, done: int, total: int) -> None:
        if self._bar is None:
            return
        if self._task is None:
            self._task = self._bar.add_task(self.what, total=total)
        self._bar.update(self._task, completed=done)

    def __exit__(self, *exc):
        if self._bar is not None:
            self._bar.__exit__(*exc)
        return False


def write_config(cfg: Config) -> None:
    from model.config import dump_toml

    sys.stdout.write(dump_toml(cfg))


def print_metrics(metrics: dict, as_json: bool = False) -> None:
    """The metrics on stdout: a table of the scalar ones, or all of them as JSON (``--json``)."""
    if as_json:
        import json

        sys.stdout.write(json.dumps(metrics, indent=2, sort_keys=True, default=str) + "\n")
        return
    from rich.table import Table

    t = Table(title="evaluation")
    t.add_column("metric")
    t.add_column("value", justify="right")
    for k, v in metrics.items():
        if isinstance(v, float):
            t.add_row(k, f"{v:.4f}")
    Console().print(t)
