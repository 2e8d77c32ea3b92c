"""`shift-label build` and `shift-label stats` (owned by the labelling pipeline)."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from pipeline import sigint as _sigint
from pipeline.labelling.manifest import BuildError

_err = Console(stderr=True)


def _fail(msg: str) -> None:
    """One line on stderr and exit 2 (bad input or a condition the user can fix); see
    pipeline/cli/README.md, "Exit codes"."""
    from rich.markup import escape

    _err.print(f"[bold red]error:[/] {escape(msg)}", highlight=False, soft_wrap=True, markup=True)
    raise typer.Exit(code=2)


def build(
    dataroot: Path = typer.Option(..., "--dataroot", help="nuScenes root (holding <version>/ and maps/), e.g. the embedded world from `shift-label world`."),
    version: str = typer.Option("v1.0-mini", "--version", help="Devkit version: v1.0-mini (splits mini_train, mini_val) or v1.0-trainval (train, train_val, val)."),
    out: Path = typer.Option(Path("data/artifacts"), "--out", help="Output root; the dataset lands in OUT/ds-<hash>/ and the reusable cache in OUT/cache/."),
    rules: str = typer.Option(None, "--rules", help="Comma-separated rule ids (default: every approved rule in --rules-dir)."),
    rules_dir: Path = typer.Option(None, "--rules-dir", help="Directory of approved rules (default: $SHIFT_WORKSPACE/rules, else ./rules when it exists, else the shipped rules)."),
    raster: str = typer.Option("cpu", "--raster", help="Raster preset: paper (480 px, 0.1 m/px), cpu (96 px, 0.5 m/px) or test (32 px, 1.5 m/px); all cover 39 m ahead, 9 behind, 24 each side."),
    renderer: str = typer.Option("fast", "--renderer", help="Who draws the rasters: fast (our re-implementation, pixel-identical to the devkit on the tested samples, ~10x faster) or devkit (its InputRepresentation). Part of the dataset hash."),
    anchors_k: int = typer.Option(415, "--anchors-k", max=100_000, help="Number of anchors K of the CoverNet set cover (epsilon is bisected to give exactly K)."),
    standstill_anchor: bool = typer.Option(True, "--standstill-anchor/--no-standstill-anchor", help="Pin the zero (standstill) trajectory as anchor 0 of the set cover (see pipeline/labelling/anchors.py)."),
    anchors_pkl: Path = typer.Option(None, "--anchors-pkl", help="Use an official CoverNet set (e.g. epsilon_4.pkl) instead of the set cover."),
    workers: int = typer.Option(None, "--workers", help="Dask LocalCluster workers (default: one per core); 0 runs in-process, serially."),
    scheduler: str = typer.Option(None, "--scheduler", help="Address of an existing Dask scheduler, e.g. tcp://host:8786 (paths must be shared)."),
    scheduler_file: Path = typer.Option(None, "--scheduler-file", help="Or the JSON file an existing Dask scheduler wrote (`dask scheduler --scheduler-file F`; paths must be shared)."),
    seed: int = typer.Option(0, "--seed", min=0, max=2**32 - 1, help="Seed of the mini val-scene draw and the set-cover subsample."),
    chunk_size: int = typer.Option(64, "--chunk-size", max=1_000_000, help="Samples per Dask task (and per raster shard / labels part)."),
    limit: int = typer.Option(None, "--limit", max=2**31 - 1, help="Only N prediction tokens of each split, an even stride over its token list (quick builds; part of the dataset id)."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bars."),
    max_rule_failures: float = typer.Option(0.01, "--max-rule-failures", min=0.0, max=1.0, help="Stop before publishing the dataset when a rule fails (raises, times out, returns a wrong mask) on more than this fraction of the samples."),
) -> None:
    """Label every anchor of every prediction sample with the approved rules and write the training artifacts.

    Writes OUT/ds-<hash>/ (anchors, samples.parquet, labels/ partitioned by split and rule,
    raster shards, failures.parquet, manifest.json last) as defined in ARTIFACTS.md. Re-running
    resumes: finished chunks are reused from OUT/cache/, and a changed rule re-labels only that
    rule. Prints the dataset directory at the end.

    Exit codes: 0 built; 2 bad input, a failing rule or a full/read-only disk (one line with the
    fix); 130 interrupted (finished chunks kept, re-run to resume).
    """
    try:
        # imported while Ctrl-C is still held from start-up: one inside an extension module's
        # initialisation (scipy, shapely) surfaces as an ImportError, not a KeyboardInterrupt
        from pipeline.labelling.job import BuildConfig, default_rules_dir
        from pipeline.labelling.job import build as run_build

        _sigint.release(typer.Exit)  # a Ctrl-C held since start-up: one line, exit 130
        # (default_rules_dir imports the rule kit and shapely: still start-up)

        cfg = BuildConfig(
            dataroot=str(dataroot),
            version=version,
            out=str(out),
            rules_dir=str(rules_dir if rules_dir is not None else default_rules_dir()),
            rules=_rule_ids(rules),
            raster=raster,
            renderer=renderer,
            anchors_k=anchors_k,
            anchors_pkl=str(anchors_pkl) if anchors_pkl else None,
            standstill_anchor=standstill_anchor,
            workers=workers,
            scheduler=scheduler,
            scheduler_file=str(scheduler_file) if scheduler_file else None,
            seed=seed,
            chunk_size=chunk_size,
            limit=limit,
            quiet=quiet,
            max_rule_failures=max_rule_failures,
        )
    except KeyboardInterrupt:
        _err.print(_sigint.STOPPED_EARLY, highlight=False, soft_wrap=True, markup=False)
        raise typer.Exit(code=130) from None

    try:
        result = run_build(cfg)
    except BuildError as exc:
        _fail(str(exc))
    except OSError as exc:  # not a full or read-only disk (those are BuildErrors): still one line
        _fail(f"{exc.filename or out}: {exc.strerror or exc}; check the path and the permissions, then "
              f"re-run the same command (finished chunks are kept in {out}/cache/)")
    except Exception as exc:
        if not _sigint.caused_by_interrupt(exc):  # e.g. an ImportError of a lazy import that a Ctrl-C broke
            raise
        _err.print(f"interrupted: finished chunks are kept in {out}/cache/; re-run the same command to resume",
                   highlight=False, soft_wrap=True, markup=False)
        raise typer.Exit(code=130) from None
    except KeyboardInterrupt:
        _err.print(f"interrupted: finished chunks are kept in {out}/cache/; re-run the same command to resume",
                   highlight=False, soft_wrap=True, markup=False)
        raise typer.Exit(code=130) from None
    m = result.manifest
    c = m["counts"]
    eps = m["anchors"]["epsilon"]
    _err.print(
        f"samples {c['samples']}, failures {c['failures']}, K={m['anchors']['K']} "
        f"(epsilon {'n/a' if eps is None else f'{eps:.3f} m'}, {m['anchors']['source']}), "
        f"rules {[r['id'] for r in m['rules']]}",
        highlight=False,
    )
    typer.echo(str(result.dataset_dir))


def _rule_ids(rules: str | None) -> tuple[str, ...] | None:
    """``--rules a,b`` as ids; None (every approved rule) when the flag is absent. A flag given with
    no id in it (``--rules ''``, ``--rules ,,``) is a mistake, not "every rule"."""
    if rules is None:
        return None
    ids = tuple(r.strip() for r in rules.split(",") if r.strip())
    if not ids:
        _fail(f"--rules {rules!r} names no rule: pass comma-separated rule ids (e.g. --rules red_light,drivable_area) "
              "or leave the flag out for every approved rule")
    return ids


def stats(
    artifacts: Path = typer.Option(..., "--artifacts", help="A dataset directory written by `shift-label build` (OUT/ds-<hash>)."),
    as_json: bool = typer.Option(False, "--json", help="Print the tables as JSON ({table: {columns, rows}}) on stdout."),
) -> None:
    """Rule statistics with DuckDB: compliance per rule x split x city, activity, and informativeness
    (how often the ground-truth anchor violates each rule)."""
    try:
        # Ctrl-C stays held through the imports and the queries (seconds): inside a DuckDB query
        # it would come out as DuckDB's RuntimeError, mid-import as anything; it is taken after
        from pipeline.labelling.stats import compute_stats

        _sigint.release(typer.Exit)  # a Ctrl-C held since start-up: one line, exit 130
        with _sigint.held():
            tables = compute_stats(artifacts)
    except BuildError as exc:
        _fail(str(exc))
    except KeyboardInterrupt:
        _err.print("interrupted: nothing was written; re-run the same command", highlight=False, soft_wrap=True,
                   markup=False)
        raise typer.Exit(code=130) from None
    if as_json:
        import json

        typer.echo(json.dumps({name: {"columns": list(cols), "rows": [list(r) for r in rows]}
                               for name, (cols, rows) in tables.items()}, default=str))
        return
    titles = {
        "compliance": "Compliant-anchor rate per rule x split x city",
        "activity": "Share of samples where the rule is active (rules out >= 1 anchor)",
        "informativeness": "Share of samples whose ground-truth anchor violates the rule",
        "failures": "Failures",
    }
    out = Console()
    for name, (cols, rows) in tables.items():
        table = Table(title=titles[name])
        for col in cols:
            table.add_column(col, justify="right" if col not in ("rule", "split", "city", "stage", "error_type") else "left")
        for row in rows:
            table.add_row(*[str(v) for v in row])
        out.print(table)


def register(app: typer.Typer) -> None:
    """Attach the `build` and `stats` commands to the shift-label app."""
    app.command("build")(build)
    app.command("stats")(stats)
