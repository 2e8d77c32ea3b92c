"""`shift-train`: train, evaluate and run the paper's experiments on `shift-label build` artifacts.

The training and experiment commands (stage1, stage2, run, experiment) take a preset
(`--preset cpu-small|paper|path.toml`) and any number of `--set section.key=value` overrides; the
resolved config is saved in the run directory (evaluate and export read it from there). Bad input
(a missing artifact dir, a schema mismatch, an unknown model or preset, a bad override) prints one
line naming the problem and the fix, and exits with status 2.
"""

from __future__ import annotations

import sys

from model._sigint import HeldSigint


def _report_held(held: HeldSigint) -> None:
    """Stop holding Ctrl-C; one that came meanwhile is one line and exit 130."""
    if held.stop():
        sys.stderr.write("interrupted: stopped before anything was written; re-run the same command\n")
        sys.stderr.flush()
        raise SystemExit(130)


# A Ctrl-C while the modules below import: recorded, reported once they are in (never a traceback).
_held = HeldSigint().start()

import functools  # noqa: E402 - after the Ctrl-C hold
import os  # noqa: E402
from pathlib import Path  # noqa: E402

import typer  # noqa: E402
from rich.markup import escape  # noqa: E402
from typer.core import TyperGroup  # noqa: E402

# the heads register the models (MODELS, listed in the help texts below); they import torch
import model.heads  # noqa: E402, F401
from model.cli_options import (  # noqa: E402
    ARTIFACTS_WHAT,
    ROLES,
    ArtifactsOpt,
    DeviceOpt,
    ModelOpt,
    OutOpt,
    PresetOpt,
    PrintConfigOpt,
    QuietOpt,
    ResumeOpt,
    SeedOpt,
    SetOpt,
    TensorboardOpt,
    at_least,
    check_seeds,
    err,
    fail,
    max_jobs,
    nonempty,
    nonempty_path,
    parse_seeds,
    print_metrics,
    progress_bar,
    seed_check,
    write_config,
)
from model.config import MODELS, Config, ConfigError, available_presets, load_config  # noqa: E402

_report_held(_held)


def _preload() -> None:
    """The heavy modules the commands import (torch and the model), under the Ctrl-C hold: a
    KeyboardInterrupt inside ``import torch`` leaves it half-initialised (segfaults, aborts)."""
    held = HeldSigint().start()
    try:
        import model.data  # noqa: F401
        import model.evaluate  # noqa: F401
        import model.experiments  # noqa: F401
        import model.export  # noqa: F401
        import model.predictor  # noqa: F401
        import model.priors  # noqa: F401
        import model.runtime  # noqa: F401
        import model.training.full  # noqa: F401 - and with it every training module
    finally:
        _report_held(held)


class _OneLineUsageErrors(TyperGroup):
    """Click's usage errors (a value of the wrong type, an unknown option, a missing one) as one
    line naming where the options are listed, exit 2, like every other refusal. (The other CLIs
    use ``pipeline.cli.oneline``; ``model`` does not import ``pipeline``.)"""

    def get_command(self, ctx, cmd_name):
        cmd = super().get_command(ctx, cmd_name)
        if cmd is not None:  # typer 0.29 shows `--quiet <bool>`, `--help <bool>` for flags
            for param in [*cmd.params, cmd.get_help_option(ctx)]:
                if getattr(param, "is_flag", False) and not param.metavar:
                    param.metavar = ""
        return cmd

    def get_help_option(self, ctx):
        option = super().get_help_option(ctx)
        if option is not None and not option.metavar:
            option.metavar = ""
        return option

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        try:
            rv = super().main(args, prog_name, complete_var, standalone_mode=False, **extra)
        except typer.TyperException as e:  # typer vendors click; NoArgsIsHelpError printed help
            if type(e).__name__ != "NoArgsIsHelpError":
                ctx = getattr(e, "ctx", None)
                hint = f" (`{ctx.command_path} --help` lists the options)" if ctx is not None else ""
                message = e.format_message() if hasattr(e, "format_message") else str(e)
                sys.stderr.write(f"error: {message}{hint}\n")
            sys.exit(2)
        sys.exit(rv if isinstance(rv, int) else 0)  # typer.Exit(code) comes back as its code


#: The Ctrl-C hold of a running `app()` (from its call until the command's body; none under
#: typer's CliRunner, which does not go through ``__call__``).
_call_hold: list[HeldSigint] = []

STOPPED_EARLY = "interrupted: stopped before anything was written; re-run the same command"


def _release_call_hold() -> None:
    """First thing in a command's body (:func:`_guard`): stop holding Ctrl-C; one held since
    start-up is one ``interrupted:`` line and exit 130 (never typer's silent 130)."""
    while _call_hold:
        held = _call_hold.pop()
        if held.stop():
            held.pending.clear()
            sys.stderr.write(STOPPED_EARLY + "\n")
            sys.stderr.flush()
            raise typer.Exit(130)


class _App(typer.Typer):
    """The `shift-train` entry point: SIGINT held from the call until the command's body (the
    imports, typer's parsing: a KeyboardInterrupt there is a silent 130 or a traceback)."""

    def __call__(self, *args, **kwargs):
        _call_hold.append(HeldSigint().start())
        try:
            _preload()
            return super().__call__(*args, **kwargs)
        finally:
            while _call_hold:  # no command ran (--help, a usage error): Ctrl-C as it was
                _call_hold.pop().stop()


app = _App(
    name="shift-train",
    cls=_OneLineUsageErrors,
    help=(
        "Train and evaluate SHIFT (HetSNGP with traffic-rule priors) and its baselines on the "
        "artifacts of `shift-label build`. Stage 1 learns a rule prior (which anchors comply with "
        "the rules), stage 2 the posterior on the ground-truth anchors regularised by that prior; "
        "`run` does both, `evaluate` scores a run on the test role, `experiment` reproduces the "
        "paper's tables over seeds. Models: " + ", ".join(MODELS) + ". Presets: cpu-small (default, "
        "2 CPU cores), smoke (seconds: checks the loop runs, numbers mean nothing), paper (ResNet-50, 480 px, GPU)."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _known_errors() -> tuple[type[BaseException], ...]:
    from model.training.errors import TrainingError

    errors: tuple[type[BaseException], ...] = (ConfigError, TrainingError, FileNotFoundError)
    from model.data import ArtifactError  # manifest, schema version, invalid or unreadable files
    from model.priors import PriorError  # missing, corrupt or mismatched priors
    from model.runtime import DeviceError, WriteError  # bad --device; disk full, read-only, ...

    return (*errors, ArtifactError, PriorError, WriteError, DeviceError)


def _config(preset: str, sets: list[str] | None, *, artifacts: str | None = None, model: str | None = None,
            seed: int | None = None, device: str | None = None, quiet: bool = False,
            extra: list[str] | None = None) -> Config:
    overrides = list(extra or [])
    if artifacts is not None:
        overrides.append(f"data.artifacts={artifacts}")
    if model is not None:
        if model not in MODELS:
            raise ConfigError(f"unknown model {model!r}; choose one of {', '.join(MODELS)}")
        overrides.append(f"model.name={model}")
    if seed is not None:
        overrides.append(f"run.seed={seed}")
    if device is not None:
        overrides.append(f"run.device={device}")
    if quiet:
        overrides.append("run.progress=false")
    from model.runtime import resolve_device
    from model.training.checks import check_ranges  # negative epochs, batch size 0, lr <= 0, ...

    cfg = check_ranges(load_config(preset, [*overrides, *(sets or [])]))
    resolve_device(cfg.run.device)  # a bogus --device is refused before --out is created
    return cfg


def _run_state(out: Path) -> str:
    """'' when --out holds no run; else 'a finished run' or 'an unfinished run'."""
    out = Path(out)
    if not out.is_dir():
        return ""
    markers = [out / "run.json", out / "stage1" / "run.json", out / "stage2", out / "prior", *out.glob("task*-*")]
    if not any(m.exists() for m in markers):
        return ""
    finished = (out / "stage2" / "done.json").exists() or (
        not (out / "stage2").exists() and not (out / "stage1").exists() and (out / "prior" / "prior.json").exists())
    return "a finished run" if finished else "an unfinished (interrupted) run"


def _refuse_existing_run(out: Path, resume: bool) -> None:
    """Without --resume, training never goes over a run already in --out."""
    state = "" if resume else _run_state(out)
    if state:
        fail(f"--out {out} already holds {state}: pass --resume to continue it, or choose another --out "
              f"(or delete {out}) to train from scratch")


def _interrupt_in_chain(e: BaseException) -> bool:
    """Whether a KeyboardInterrupt is in ``e``'s ``__cause__`` / ``__context__`` chain (a Ctrl-C
    that landed inside an import surfaces as "ImportError: initialization failed", a library's
    own error, ...)."""
    todo, seen = [e], set()
    while todo:
        x = todo.pop()
        if x is None or id(x) in seen:
            continue
        if isinstance(x, KeyboardInterrupt):
            return True
        seen.add(id(x))
        todo += [x.__cause__, x.__context__]
    return False


def _interrupted(msg: str) -> None:
    msg = msg or ("stopped before an epoch finished; files already finished are kept: re-run the same "
                  "command with --resume to continue")
    err.print(f"[bold yellow]interrupted:[/] {escape(msg)}", highlight=False, soft_wrap=True)
    raise typer.Exit(130) from None


_TRAINING_COMMANDS = ("stage1", "stage2", "run")


def _rerun_hint(command: str) -> str:
    """How to carry on after a failed write in ``command`` (the function name of a command)."""
    if command in _TRAINING_COMMANDS:
        return "re-run the same command with --resume"
    if command == "experiment":
        return "re-run the same command (it resumes by default; --fresh retrains)"
    return "re-run the same command"


def _guard(fn):
    """Turn the known bad-input errors into one line + exit 2 (others keep their traceback)."""

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):
        try:
            _release_call_hold()  # a Ctrl-C held since start-up: one line, exit 130
            return fn(*args, **kwargs)
        except (typer.Exit, typer.Abort):
            raise
        except KeyboardInterrupt as e:  # Ctrl-C: what was kept and how to resume
            _interrupted(str(e))
        except Exception as e:
            if _interrupt_in_chain(e):  # Ctrl-C inside an import, re-raised as ImportError & co.
                _interrupted("")
            if isinstance(e, _known_errors()):
                fail(str(e) if not isinstance(e, FileNotFoundError) else f"file not found: {e.filename or e}")
            if isinstance(e, OSError):  # any other IO failure: one line, not a traceback
                fail(f"{e.filename or 'I/O'}: {e.strerror or e}; check the path, the free space and the permissions "
                      f"(finished files are intact: {_rerun_hint(fn.__name__)})")
            raise

    return wrapped


@app.command()
@_guard
def stage1(
    artifacts: str = ArtifactsOpt, out: Path = OutOpt, model: str = ModelOpt, preset: str = PresetOpt,
    sets: list[str] = SetOpt, mode: str = typer.Option(None, "--mode", help="unified | chained (stage1.mode)."),
    seed: int = SeedOpt, device: str = DeviceOpt, resume: bool = ResumeOpt, quiet: bool = QuietOpt,
    tensorboard: bool = TensorboardOpt, print_config: bool = PrintConfigOpt,
) -> None:
    """Stage 1: learn the rule prior (multi-label rule compliance of every anchor); writes the prior to OUT/prior/."""
    from model.training.stage1 import run_stage1

    extra = ([f"stage1.mode={mode}"] if mode else []) + (["run.tensorboard=true"] if tensorboard else [])
    cfg = _config(preset, sets, artifacts=artifacts, model=model, seed=seed, device=device, quiet=quiet, extra=extra)
    if print_config:
        return write_config(cfg)
    _refuse_existing_run(out, resume)
    path = run_stage1(cfg, out, resume=resume)
    err.print(f"prior written to {path}")


@app.command()
@_guard
def stage2(
    artifacts: str = ArtifactsOpt, out: Path = OutOpt, model: str = ModelOpt, preset: str = PresetOpt,
    prior: Path = typer.Option(None, "--prior", help="Prior directory from `shift-train stage1` (OUT/prior; models with rules)."),
    from_scratch: bool = typer.Option(False, "--from-scratch", help="Random init instead of the prior's weights."),
    sets: list[str] = SetOpt, seed: int = SeedOpt, device: str = DeviceOpt, resume: bool = ResumeOpt,
    quiet: bool = QuietOpt, tensorboard: bool = TensorboardOpt, print_config: bool = PrintConfigOpt,
) -> None:
    """Stage 2: train the posterior on the ground-truth anchors, regularised by --prior."""
    from model.training.stage2 import run_stage2

    extra = (["stage2.init_from_prior=false"] if from_scratch else []) + (["run.tensorboard=true"] if tensorboard else [])
    cfg = _config(preset, sets, artifacts=artifacts, model=model, seed=seed, device=device, quiet=quiet, extra=extra)
    if print_config:
        return write_config(cfg)
    _refuse_existing_run(out, resume)
    res = run_stage2(cfg, out, prior, resume=resume)
    err.print(f"best epoch {res.best_epoch + 1}: val NLL {res.best_value:.4f}; run dir {out}")


@app.command()
@_guard
def run(
    artifacts: str = ArtifactsOpt, out: Path = OutOpt, model: str = ModelOpt, preset: str = PresetOpt,
    sets: list[str] = SetOpt, from_scratch: bool = typer.Option(False, "--from-scratch", help="Stage 2 from random init."),
    evaluate: bool = typer.Option(True, "--evaluate/--no-evaluate", help="Evaluate on the test role at the end."),
    seed: int = SeedOpt, device: str = DeviceOpt, resume: bool = ResumeOpt, quiet: bool = QuietOpt,
    tensorboard: bool = TensorboardOpt, print_config: bool = PrintConfigOpt,
) -> None:
    """Stage 1 (if the model uses rules) + stage 2 (+ evaluation) into one run directory."""
    from model.evaluate import evaluate_run
    from model.training.full import run_full

    extra = (["stage2.init_from_prior=false"] if from_scratch else []) + (["run.tensorboard=true"] if tensorboard else [])
    cfg = _config(preset, sets, artifacts=artifacts, model=model, seed=seed, device=device, quiet=quiet, extra=extra)
    if print_config:
        return write_config(cfg)
    _refuse_existing_run(out, resume)
    res, _ = run_full(cfg, out, resume=resume)
    err.print(f"best epoch {res.best_epoch + 1}: val NLL {res.best_value:.4f}")
    if evaluate and os.environ.get("RANK", "0") == "0":  # under torchrun: rank 0 only
        print_metrics(evaluate_run(out))


@app.command("evaluate")
@_guard
def evaluate_cmd(
    run_dir: Path = typer.Argument(..., help="A run directory of `shift-train run` / `stage2`."),
    role: str = typer.Option(None, "--role", help="train | val | test (default eval.role = test)."),
    figures: int = typer.Option(None, "--figures", help="Number of BEV figures (eval.n_qualitative, >= 0).",
                                callback=at_least(0, "--figures")),
    artifacts: str = typer.Option(None, "--artifacts", "-a", help="Use another artifact dir (same anchors).",
                                  parser=nonempty("--artifacts", ARTIFACTS_WHAT)),
    device: str = DeviceOpt,
    eval_seed: int = typer.Option(0, "--seed", help="Evaluation seed of the Monte-Carlo passes (recorded as eval_seed).",
                                  callback=seed_check("--seed")),
    batch_size: int = typer.Option(None, "--batch-size", help="Evaluation batch size (data.eval_batch_size); "
                                   "the metrics do not depend on it.", callback=at_least(1, "--batch-size")),
    quiet: bool = QuietOpt,
    as_json: bool = typer.Option(False, "--json", help="Print metrics.json on stdout instead of a table."),
) -> None:
    """Score a trained run: metrics.json, per_sample.parquet, reliability diagram and BEV figures in RUN_DIR/eval/."""
    from model.evaluate import evaluate_run

    if role is not None and role not in ROLES:
        raise ConfigError(f"--role {role!r}: choose one of {', '.join(ROLES)}")
    with progress_bar(quiet, "evaluate") as bar:
        metrics = evaluate_run(run_dir, role=role, n_qualitative=figures, device=device, artifacts=artifacts,
                               seed=eval_seed, batch_size=batch_size, progress=bar)
    print_metrics(metrics, as_json)


@app.command()
@_guard
def experiment(
    name: str = typer.Argument(..., help="full | reduced | geo | ablation (the paper's Tables I-IV), or all (the four in turn, + OUT/index.md)."),
    artifacts: str = ArtifactsOpt,
    out: Path = typer.Option(Path("results"), "--out", "-o", help="Results root; writes OUT/NAME/.",
                             parser=nonempty_path("--out", "the results root (default results)")),
    seeds: str = typer.Option("0,1,2,3,4", "--seeds", help="Comma-separated seeds (>= 0), or a count (e.g. 3).",
                              callback=check_seeds),
    preset: str = PresetOpt, sets: list[str] = SetOpt,
    rows: str = typer.Option(None, "--rows", help="Comma-separated row slugs or model names to run (default all)."),
    fresh: bool = typer.Option(False, "--fresh", help="Retrain even where finished runs exist."),
    jobs: int = typer.Option(1, "--jobs", "-j", help="Runs trained in parallel processes (>= 1, at most 4 per CPU "
                             "core; 2 is right for a 2-core machine).", callback=at_least(1, "--jobs", max_jobs(),
                                                                          " (4 per CPU core)")),
    eval_seed: int = typer.Option(0, "--eval-seed", help="Evaluation seed of every run's Monte-Carlo passes.",
                                  callback=seed_check("--eval-seed")),
    quiet: bool = QuietOpt,
) -> None:
    """Run a named protocol over seeds and write OUT/NAME/table.md (mean ± std, paired differences vs SNGP_U
    with 95 % intervals, rule violations, prior quality) and its figures, like the paper."""
    from model.experiments import run_all, run_experiment, write_index

    seed_list = parse_seeds(seeds)
    extra = list(sets or []) + (["run.progress=false"] if quiet else [])
    from model.training.checks import check_ranges

    check_ranges(load_config(preset, extra))  # fail fast on a bad preset/override or an out-of-range value
    if not Path(artifacts).is_dir():
        raise ConfigError(f"artifact directory {artifacts!r} does not exist; build one with `shift-label build`")
    _precheck_experiment(name, artifacts, preset, extra, seed_list, rows)
    log = lambda s: err.print(s, highlight=False, markup=False)  # noqa: E731
    if name == "all":
        if rows:
            raise ConfigError("--rows selects rows of one experiment; drop it with `experiment all`")
        index = run_all(artifacts, out=out, seeds=seed_list, preset=preset, overrides=extra, resume=not fresh,
                        jobs=jobs, eval_seed=eval_seed, log=log)
        sys.stdout.write(index.read_text())
        return
    table = run_experiment(name, artifacts, out=out, seeds=seed_list, preset=preset, overrides=extra,
                           resume=not fresh, rows=rows.split(",") if rows else None, jobs=jobs,
                           eval_seed=eval_seed, log=log)
    write_index(out)  # OUT/index.md lists every table OUT now holds, each as it was run
    sys.stdout.write(table.read_text())


def _precheck_experiment(name: str, artifacts: str, preset: str, extra: list[str], seeds: list[int],
                         rows: str | None) -> None:
    """Every run of the experiment gets a config in range and a training set it can train on (a
    fraction that leaves one sample, an unknown backbone in a row's overrides): refused before
    OUT/NAME/ is created."""
    from model.experiments import EXPERIMENTS, PROTOCOLS
    from model.training.checks import check_ranges, check_train_size
    from model.training.context import open_artifacts

    wanted = rows.split(",") if rows else None
    checked: set[tuple[str, ...]] = set()
    for exp in (EXPERIMENTS if name == "all" else (name,)):
        protocol = PROTOCOLS.get(exp)
        if protocol is None:
            return  # run_experiment names the valid experiments
        for row in protocol.rows:
            if wanted is not None and not (row.slug in wanted or row.model in wanted or row.run_slug in wanted):
                continue
            sets = (*extra, *row.overrides, f"model.name={row.model}", f"run.seed={seeds[0]}",
                    f"data.artifacts={artifacts}")
            if sets in checked or row.model not in MODELS:
                continue
            checked.add(sets)
            cfg = check_ranges(load_config(preset, list(sets)))
            if not checked - {sets}:
                open_artifacts(cfg)  # once: the artifacts are valid (check_train_size reads them)
            check_train_size(cfg)


@app.command()
@_guard
def export(
    run_dir: Path = typer.Argument(..., help="A run directory of `shift-train run` / `stage2`."),
    fmt: str = typer.Option("nuscenes", "--format", help="nuscenes: the devkit's prediction-challenge JSON "
                            "(global frame, top-k modes with probabilities)."),
    out: Path = typer.Option(None, "--out", "-o", help="File to write (default RUN_DIR/eval/nuscenes_<role>.json).",
                             parser=nonempty_path("--out", "the file to write (or leave --out out for the default)")),
    role: str = typer.Option("test", "--role", help="train | val | test."),
    top_k: int = typer.Option(10, "--top-k", help="Modes per prediction, 1..25 (the devkit's limit); the "
                              "devkit's OffRoadRate counts every mode.", callback=at_least(1, "--top-k")),
    artifacts: str = typer.Option(None, "--artifacts", "-a", help="Use another artifact dir (same anchors).",
                                  parser=nonempty("--artifacts", ARTIFACTS_WHAT)),
    device: str = DeviceOpt,
    eval_seed: int = typer.Option(0, "--seed", help="Seed of the Monte-Carlo passes (as `evaluate --seed`).",
                                  callback=seed_check("--seed")),
    quiet: bool = QuietOpt,
) -> None:
    """Write a run's predictions for the nuScenes prediction challenge (the devkit's JSON); score them with
    `shift-label devkit-eval --predictions FILE --dataroot DIR --version V`. Prints the file's path."""
    from model.export import export_nuscenes

    if fmt != "nuscenes":
        raise ConfigError(f"--format {fmt!r}: the only format is nuscenes")
    if role not in ROLES:
        raise ConfigError(f"--role {role!r}: choose {', '.join(ROLES[:-1])} or {ROLES[-1]}")
    path = out if out is not None else Path(run_dir) / "eval" / f"nuscenes_{role}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    with progress_bar(quiet, "export") as bar:
        summary = export_nuscenes(run_dir, path, role=role, top_k=top_k, seed=eval_seed, artifacts=artifacts,
                                  device=device, progress=bar)
    t = summary["temperature"]
    err.print(f"{summary['count']} predictions of the {role} role, top {top_k} modes, seed {eval_seed}, "
              f"temperature {'none' if t is None else f'{t:.3f}'} ({summary['temperature_source']})",
              highlight=False, markup=False)
    sys.stdout.write(f"{path}\n")


@app.command()
def presets() -> None:
    """List the available presets."""
    for p in available_presets():
        typer.echo(p)


if __name__ == "__main__":
    app()
