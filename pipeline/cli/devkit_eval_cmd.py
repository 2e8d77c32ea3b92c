"""`shift-label devkit-eval`: score prediction-challenge JSON with the nuScenes devkit's own metrics."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from pipeline import sigint as _sigint


def devkit_eval(
    predictions: Path = typer.Option(..., "--predictions", "-p", help="Prediction JSON: `shift-train export RUN --format nuscenes` (or any model's, in the devkit's format)."),
    dataroot: Path = typer.Option(..., "--dataroot", help="nuScenes dataroot the predictions are for (holds VERSION/ and maps/)."),
    version: str = typer.Option(..., "--version", help="Table version, e.g. v1.0-mini or v1.0-trainval."),
    config: str = typer.Option("predict_2020_icra.json", "--config", help="A devkit prediction config (its configs/ folder) or a path to one."),
    offroad: bool = typer.Option(True, "--offroad/--no-offroad", help="Include OffRoadRate (rasterises the four maps' drivable area: ~9 s, ~3 GB)."),
    out: Path = typer.Option(None, "--out", "-o", help="Also write the metrics as JSON to this file (atomically)."),
    as_json: bool = typer.Option(False, "--json", help="Print the metrics as JSON on stdout instead of a table."),
) -> None:
    """Score predictions with `nuscenes.eval.prediction.compute_metrics` and the devkit's config
    (MinADE/MinFDE/MissRate at k = 1, 5, 10 and OffRoadRate), as the challenge does.

    The table (or --json) goes to stdout. Exit codes: 0 scored; 2 bad predictions, dataroot or config (one
    line with the fix); 130 interrupted (nothing written).
    """
    try:
        _sigint.release(typer.Exit)  # a Ctrl-C held since start-up: one line, exit 130
        from pipeline.devkit_eval import DevkitEvalError, score_predictions

        try:
            res = score_predictions(predictions, dataroot, version, config, offroad=offroad)
        except DevkitEvalError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None
        if out is not None:
            from pipeline.atomic import atomic_write_json

            try:
                atomic_write_json(out, res, sort_keys=False)
            except OSError as e:
                typer.echo(f"error: could not write {e.filename or out} ({e.strerror or e}); choose a writable "
                           "--out (nothing else was written)", err=True)
                raise typer.Exit(2) from None
    except KeyboardInterrupt:
        typer.echo("interrupted: nothing was written; re-run the same command", err=True)
        raise typer.Exit(130) from None
    if as_json:
        typer.echo(json.dumps(res["metrics"], indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"nuScenes devkit metrics ({res['count']} predictions, {res['config']})")
    t.add_column("metric")
    t.add_column("value", justify="right")
    for k, v in res["metrics"].items():
        t.add_row(k, f"{v:.4f}")
    Console().print(t)


def register(app: typer.Typer) -> None:
    """Attach the `devkit-eval` command to the shift-label app."""
    app.command("devkit-eval")(devkit_eval)
