"""`shift-label world`: generate the embedded nuScenes-format world."""

from __future__ import annotations

from pathlib import Path

import typer

from pipeline import sigint as _sigint

#: More world processes than this only waits on each other (a scene is one task; mini has 10).
MAX_WORKERS = 256
PRESET_HELP = "mini (the 10 v1.0-mini scenes, seconds), small (154 trainval scenes), full (all 850 trainval scenes)."


def world(
    preset: str = typer.Option("mini", "--preset", "-p", help=PRESET_HELP),
    out: Path = typer.Option(
        None,
        "--out",
        "-o",
        help="Directory to write the dataroot into (created; must be empty unless --force).",
    ),
    seed: int = typer.Option(0, "--seed", min=0, max=2**32 - 1, help="Seed of the traffic simulation (maps are fixed), 0 .. 2^32-1."),
    force: bool = typer.Option(
        False,
        "--force",
        help="Replace a non-empty --out, once the new world is complete (two renames with Ctrl-C held: --out ends up with the old world or the new one, never a mix).",
    ),
    workers: int = typer.Option(
        0, "--workers", min=0, max=MAX_WORKERS, help=f"Worker processes (0 = one per CPU, at most {MAX_WORKERS}). The output is identical for any value, except the workers and generation_seconds fields of shift_world/world.json."
    ),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
) -> None:
    """Generate the synthetic world in nuScenes v1.0 + map-expansion 1.3 format.

    Boston drives on the right over a grid with signalised and stop-sign junctions; the three Singapore maps drive on the left with curved roads, T-junctions, a yield merge, a roundabout and a five-leg junction. Traffic obeys hidden signal phases, stop signs, yields and pedestrians, except a small recorded fraction of violations (DIR/shift_world/violations.json). The result loads with NuScenes, NuScenesMap, PredictHelper and get_prediction_challenge_split unmodified. It is written into a hidden sibling directory and renamed onto --out when complete (with --force: the old world is moved aside, the new one renamed in, the old one removed), so --out never holds a partial world.
    """
    try:
        # still under the start-up hold
        from pipeline.world.generate import WorldError, generate_world

        _sigint.release(typer.Exit)  # a Ctrl-C held since start-up: one line, exit 130
    except KeyboardInterrupt:
        typer.echo(_sigint.STOPPED_EARLY, err=True)
        raise typer.Exit(130) from None
    try:
        s = generate_world(
            out, preset=preset, seed=seed, force=force, workers=workers or None, progress=not quiet
        )
    except WorldError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    except OSError as e:  # disk full, read-only: the partial world is removed, --out untouched
        typer.echo(f"error: could not write {e.filename or out} ({e.strerror or e}): free some space or fix the "
                   "permissions, then re-run the same command (--out was left as it was)", err=True)
        raise typer.Exit(2) from None
    except KeyboardInterrupt:
        typer.echo("interrupted: the partial world was removed and --out was left as it was: re-run the same "
                   "command", err=True)
        raise typer.Exit(130) from None
    typer.echo(
        f"wrote {s.out}: {s.version}, {s.scenes} scenes, {s.samples} samples, {s.annotations} annotations, "
        f"{s.prediction_tokens} prediction tokens, {s.violations} violations recorded, {s.seconds:.1f} s"
    )


def register(app: typer.Typer) -> None:
    """Attach the `world` command to the shift-label app."""
    app.command("world")(world)
