"""`shift-rules`: turn natural-language traffic rules into reviewed rule checks.

    shift-rules generate "<rule>"    retrieve map-API knowledge, ask the local LLM (Ollama) for a
                                     rule function, check it statically, try it in a sandbox on
                                     real scenes, repair, and queue it for review
    shift-rules review               review pending candidates (interactive), or
    shift-rules review --list        / review <id> --approve / review <id> --reject --reason "..."
    shift-rules index                build or inspect the retrieval index; --query to test it
    shift-rules pin <id> --reviewer  (re-)approve a hand-edited or hand-written rule in rules/
                                     (static check + sandboxed trial, then a signed approval)
    shift-rules keys                 the approval keys: where the signing key lives, which
                                     public keys are trusted; --trust FILE.pub, --init

Exit codes (the same in every command and in `shift-label`, `shift-train`; see
pipeline/cli/README.md): 0 done; 1 the command ran and the rule code did not pass its checks
(`generate`: no attempt passed; `review --recheck`, `review --approve`, `pin`: the code
fails the static check or the sandboxed trial, nothing approved); 2 bad input or a
refusal, with one line naming the fix; 130 interrupted (Ctrl-C), with one line saying what was
kept.
"""

from __future__ import annotations

from pipeline import sigint as _sigint

_sigint.hold()  # a Ctrl-C during the imports below: one line and exit 130, not a traceback
try:
    import functools
    import sys
    from collections.abc import Callable
    from pathlib import Path
    from typing import TypeVar

    import typer
    from rich.console import Console

    from pipeline.cli.oneline import HeldStartTyper
    from pipeline.rulekit.rule_sets import NEW_RULE_SET, known_sets_text
finally:
    _sigint.release()


app = HeldStartTyper(
    name="shift-rules",
    help=(
        "Author traffic-rule checks with a local LLM and a human in the loop. `generate` drafts a "
        "rule function from a natural-language rule (RAG over the nuScenes map API + Ollama), "
        "checks it statically, runs it in a sandbox on a few scenes and stores it as a pending "
        "candidate; `review` shows candidates and approves them into rules/ (hash-pinned, signed, "
        "with provenance) or rejects them. Paths are relative to the workspace (--workspace, "
        "$SHIFT_WORKSPACE, or the current directory)."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

WorkspaceOpt = typer.Option(None, "--workspace", "-w", help="Workspace root (default: $SHIFT_WORKSPACE or the current directory).")
DatarootOpt = typer.Option(None, "--dataroot", help="nuScenes dataroot for the trial runs (default: data/worlds/mini, generated if missing).")
VersionOpt = typer.Option("v1.0-mini", "--version", help="nuScenes table version of --dataroot (e.g. v1.0-trainval).")
HostOpt = typer.Option(None, "--host", help="Ollama server (default: $OLLAMA_HOST, else 127.0.0.1:11434).")
EmbedderOpt = typer.Option("auto", "--embedder", help="Retrieval embedder: auto (Ollama if it has the embed model, else MiniLM), ollama, minilm, hashing.")


#: The exit code of a command that ran to the end and whose rule code did not pass its checks.
EXIT_CHECKS_FAILED = 1
#: Bad input, a missing server/model/world, or a refusal: one line with the fix.
EXIT_BAD_INPUT = 2
#: Interrupted (Ctrl-C): one line saying what was kept and how to go on.
EXIT_INTERRUPTED = 130
CHECKS_EPILOG = ("Exit codes: 0 done; 1 the rule code did not pass the static check or the trial "
                 "(nothing approved; see the message); 2 bad input or a refusal (one line with the "
                 "fix); 130 interrupted (one line: what was kept).")
EPILOG = ("Exit codes: 0 done; 2 bad input or a refusal (one line with the fix); 130 interrupted "
          "(one line: what was kept).")

F = TypeVar("F", bound=Callable[..., None])


def _fail(console: Console, msg: str, code: int = EXIT_BAD_INPUT) -> None:
    """One ``error:`` line on stderr (whichever console the command prints its results to) and exit."""
    err = console if console.stderr else Console(stderr=True, highlight=False, soft_wrap=True)
    err.print(f"[bold red]error:[/bold red] {msg}", highlight=False)
    raise typer.Exit(code)


def _interrupted(msg: str) -> None:
    """One line on stderr saying what was kept, and exit 130 (no traceback)."""
    from rich.markup import escape

    Console(stderr=True, highlight=False, soft_wrap=True).print(
        f"[bold yellow]interrupted:[/bold yellow] {escape(msg)}")
    raise typer.Exit(EXIT_INTERRUPTED)


def _os_error(exc: OSError) -> str:
    where = exc.filename or "a file"
    return (f"could not read or write {where} ({exc.strerror or exc}); check the path, the free "
            "space and the permissions, then re-run the same command (files are replaced whole, "
            "so what was there is intact)")


def _guarded(kept: str) -> Callable[[F], F]:
    """Ctrl-C in the command: one line (the KeyboardInterrupt's own message, else ``kept``) and
    exit 130; an OS error (disk full, permissions) not handled by the command: one line, exit 2."""

    def deco(fn: F) -> F:
        @functools.wraps(fn)
        def wrapped(*args, **kwargs) -> None:
            try:
                _sigint.release(typer.Exit)  # a Ctrl-C held since start-up: one line, exit 130
                fn(*args, **kwargs)
            except KeyboardInterrupt as exc:
                _interrupted(str(exc) or kept)
            except typer.Exit:
                raise
            except Exception as exc:
                if _sigint.caused_by_interrupt(exc):  # a Ctrl-C inside an import or a library callback
                    _interrupted(kept)
                if not isinstance(exc, OSError):
                    raise
                _fail_escaped(Console(stderr=True, highlight=False, soft_wrap=True), _os_error(exc))

        return wrapped  # type: ignore[return-value]

    return deco


def _fail_escaped(console: Console, msg: str, code: int = EXIT_BAD_INPUT) -> None:
    """``_fail`` for messages that may carry untrusted text (rule/candidate content, paths):
    control characters and rich markup are escaped."""
    from pipeline.authoring.review import safe_markup

    _fail(console, safe_markup(msg, 4000), code)


@app.command(epilog=CHECKS_EPILOG)
@_guarded("stopped before the first attempt finished; nothing was stored (a half-built retrieval "
          "index is rebuilt on the next run): re-run the same command")
def generate(
    rule: str = typer.Argument(..., help='The traffic rule in plain words, e.g. "Stop at red lights".'),
    model: str = typer.Option("llama3.3", "--model", "-m", help="Ollama model that writes the code."),
    max_attempts: int = typer.Option(3, "--max-attempts", min=1, max=10, help="Generation + repair rounds."),
    dataroot: Path | None = DatarootOpt,
    version: str = VersionOpt,
    host: str | None = HostOpt,
    timeout: float = typer.Option(600.0, "--timeout", min=1.0, max=86400.0, help="Whole-request deadline for the LLM, in seconds (connect, first byte and the full streamed reply together)."),
    embedder: str = EmbedderOpt,
    embed_model: str = typer.Option("nomic-embed-text", "--embed-model", help="Ollama embedding model (with --embedder ollama/auto)."),
    temperature: float = typer.Option(0.2, "--temperature", min=0.0, max=2.0, help="Sampling temperature (low: conservative code)."),
    seed: int = typer.Option(0, "--seed", min=0, help="Sampling seed sent to Ollama, >= 0 (repeatable drafts; a negative seed would make Ollama draw one at random)."),
    num_ctx: int = typer.Option(16384, "--num-ctx", min=2048, help="Context window requested from Ollama (the prompt with retrieved passages is ~6-10k tokens)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="Do not stream the LLM's reply."),
    workspace: Path | None = WorkspaceOpt,
) -> None:
    """Draft a rule check with the LLM, check it, try it on real scenes, queue it for review."""
    from pipeline.authoring.embedders import EmbedderUnavailable
    from pipeline.authoring.generate import GenerateConfig, Progress
    from pipeline.authoring.generate import generate as run_generate
    from pipeline.authoring.index import IndexUnreadable
    from pipeline.authoring.llm import DEFAULT_OPTIONS, LLMConfig, LLMError
    from pipeline.authoring.prompting import PromptError
    from pipeline.authoring.trial import TrialWorldError
    from pipeline.authoring.workspace import Workspace, WorldMissing

    console = Console(highlight=False, soft_wrap=True)
    err = Console(stderr=True, highlight=False, soft_wrap=True)
    if not rule.strip():
        _fail(err, "the rule text is empty", 2)
    if not model.strip():
        _fail(err, "--model is empty: pass the Ollama model that writes the code (e.g. --model llama3.3)", 2)
    ws = Workspace.resolve(workspace)
    root = ws.dataroot(dataroot)
    cfg = GenerateConfig(
        rule_text=rule.strip(), workspace=ws, dataroot=root, version=version,
        llm=LLMConfig(model=model, host=host, timeout_s=timeout,
                      options={**DEFAULT_OPTIONS, "temperature": temperature, "seed": seed,
                               "num_ctx": num_ctx}),
        max_attempts=max_attempts, embedder=embedder, embed_model=embed_model,
        dataroot_is_default=dataroot is None,
    )

    # The LLM's reply is untrusted text: streamed with every control/escape/bidi character
    # escaped (a raw ESC[1A ESC[2K would hide lines from the person watching).
    from pipeline.authoring.review import escape_source, safe_markup
    from pipeline.confine import escape_text

    def on_attempt(n, findings, trial):
        console.print()
        bad = [f for f in findings if f.severity == "error"]
        if not bad:
            console.print(f"[green]attempt {n}: passed the static check and the trial[/green]")
        else:
            console.print(f"[yellow]attempt {n}: {len(bad)} problem(s)[/yellow]")
            for f in bad[:8]:
                console.print(f"  - {escape_text(str(f), 2000)}", markup=False)

    progress = Progress(
        status=lambda m: console.print(f"[dim]> {safe_markup(m)}[/dim]"),
        token=None if quiet else (lambda t: console.print(escape_source(t)[0], end="", markup=False, highlight=False)),
        attempt_done=on_attempt,
    )
    try:
        cand = run_generate(cfg, progress)
    except LLMError as e:
        _fail(err, str(e))
    except (EmbedderUnavailable, IndexUnreadable, PromptError, WorldMissing, TrialWorldError,
            ValueError) as e:
        _fail_escaped(err, str(e))
    if cand.status == "pending":
        console.print(f"candidate [bold]{cand.id}[/bold] is pending review: "
                      f"`shift-rules review {cand.id}`")
        console.print(cand.id, markup=False)
        return
    llm_errors = [h["error"] for h in cand.history if h.get("action") == "llm-error"]
    if llm_errors:
        _fail(err, f"{llm_errors[-1]} (the attempts so far are stored as candidate {cand.id})")
    _fail(err, f"no attempt passed the checks after {len(cand.attempts)} attempt(s); the "
               f"candidate is stored as failed ({cand.id}): edit and re-check it with "
               f"`shift-rules review {cand.id}`, or try again with more --max-attempts",
          EXIT_CHECKS_FAILED)


@app.command(epilog=CHECKS_EPILOG)
@_guarded("nothing is half-written (every file is replaced whole); `shift-rules review --list "
          "--all` shows where each candidate stands: re-run the same command (an approval that "
          "already wrote rules/<id>.py needs --replace)")
def review(
    candidate_id: str | None = typer.Argument(None, help="Candidate id (see --list)."),
    list_: bool = typer.Option(False, "--list", help="Print the reviewable candidates, one per line: id, status, rule."),
    all_: bool = typer.Option(False, "--all", help="With --list: every candidate, whatever its status."),
    approve_: bool = typer.Option(False, "--approve", help="Approve <id> into rules/: re-runs the static check and the trial on candidate.py's bytes, then pins and signs exactly those bytes."),
    sha256: str | None = typer.Option(None, "--sha256", help="With --approve: the sha256 (at least 8 leading hex digits) that `review <id>` showed; refused if candidate.py no longer has it."),
    reject_: bool = typer.Option(False, "--reject", help="Reject <id> (needs --reason)."),
    reason: str | None = typer.Option(None, "--reason", help="Why the candidate is rejected."),
    reviewer: str | None = typer.Option(None, "--reviewer", help="Who approves (default: $SHIFT_REVIEWER or the login name)."),
    rule_id: str | None = typer.Option(None, "--rule-id", help="File name of the approved rule (default: from the rule text)."),
    rule_set: str | None = typer.Option(None, "--rule-set", help=f"Rule set of the approved rule: {known_sets_text()} (default: {NEW_RULE_SET}, a newly authored rule; part of the unified prior). Another name is refused."),
    replace: bool = typer.Option(False, "--replace", help="Allow approving over an existing rule file."),
    recheck_: bool = typer.Option(False, "--recheck", help="Re-run the checks and the trial on candidate.py (after an edit)."),
    dataroot: Path | None = typer.Option(None, "--dataroot", help="Trial world for --recheck (default: the one the candidate used) and --approve (default: the embedded world)."),
    version: str | None = typer.Option(None, "--version", help="Table version for --dataroot."),
    workspace: Path | None = WorkspaceOpt,
) -> None:
    """Review candidates: interactive by default; --list, --approve, --reject for scripts.

    `review <id>` prints candidate.py (control and escape characters shown escaped) and its
    sha256; `review <id> --approve --sha256 <prefix>` approves exactly those bytes. Approval
    re-runs the static check and the trial (the verdict in candidate.json is not trusted) and
    signs the approval with your key (see `shift-rules keys`).
    """
    from pipeline.authoring.candidates import CandidateError, CandidateStore
    from pipeline.authoring.review import (
        REVIEWABLE,
        ChecksFailed,
        ReviewError,
        approve,
        default_reviewer,
        interactive,
        recheck,
        reject,
        show,
    )
    from pipeline.authoring.trial import TrialWorldError
    from pipeline.authoring.workspace import Workspace, WorldMissing
    from pipeline.confine import escape_text
    from pipeline.rulekit.loader import RuleIntegrityError
    from pipeline.rulekit.trust import TrustError

    console = Console(highlight=False)  # wraps: code and tables fit the terminal
    err = Console(stderr=True, highlight=False, soft_wrap=True)
    ws = Workspace.resolve(workspace)
    store = CandidateStore(ws.candidates_dir)
    who = reviewer or default_reviewer()
    if sum([list_, approve_, reject_, recheck_]) > 1:
        _fail(err, "use one of --list, --approve, --reject, --recheck at a time", 2)
    if sha256 is not None and not approve_:
        _fail(err, "--sha256 goes with --approve", 2)
    try:
        if list_:
            listed = store.list(None if all_ else REVIEWABLE)
            for c in listed:
                typer.echo(f"{escape_text(c.id)}\t{escape_text(c.status)}\t{escape_text(c.rule_text, 2000)}")
            if not listed:  # stdout stays empty (a script reads the list); a person reads this
                err.print(f"no {'' if all_ else 'reviewable '}candidates in {ws.candidates_dir}"
                          + ("" if all_ else " (--all lists every status)"), markup=False)
            return
        if (approve_ or reject_ or recheck_) and not candidate_id:
            _fail(err, "name the candidate: shift-rules review <id> --approve (ids: --list)", 2)
        if approve_:
            path = approve(store, ws, candidate_id, reviewer=who, rule_id=rule_id,
                           rule_set=rule_set, replace=replace, expect_sha256=sha256,
                           dataroot=dataroot, version=version)
            c = store.load(candidate_id)
            console.print(f"approved {candidate_id}: wrote {path} (and "
                          f"{path.with_suffix('.toml').name}), sha256 {c.rule.get('sha256')}, "
                          "checks and trial re-run on these bytes, approval signed",
                          markup=False, soft_wrap=True)
            console.print(f"rule text: {escape_text(c.rule_text, 2000)}", markup=False, soft_wrap=True)
            return
        if reject_:
            reject(store, candidate_id, reviewer=who, reason=reason or "")
            console.print(f"rejected {candidate_id}")
            return
        if recheck_:
            c = recheck(store, ws, store.load(candidate_id), by=who, dataroot=ws.dataroot(dataroot) if dataroot else None, version=version)
            show(console, store, c)
            if c.status != "pending":
                raise typer.Exit(EXIT_CHECKS_FAILED)
            return
        if candidate_id:
            c = store.load(candidate_id)
            if sys.stdin.isatty() and c.status in REVIEWABLE:
                interactive(console, store, ws, only=candidate_id)
            else:
                show(console, store, c)
            return
        if not sys.stdin.isatty():
            _fail(err, "interactive review needs a terminal; use --list, "
                       "<id> --approve or <id> --reject --reason \"...\"", 2)
        interactive(console, store, ws)
    except ChecksFailed as e:
        _fail_escaped(err, str(e), EXIT_CHECKS_FAILED)
    except (ReviewError, CandidateError, WorldMissing, TrialWorldError, RuleIntegrityError,
            TrustError) as e:
        _fail_escaped(err, str(e))


@app.command(epilog=EPILOG)
@_guarded("the retrieval index was not finished; it is rebuilt on the next run: re-run the same "
          "command")
def index(
    query: str | None = typer.Option(None, "--query", help="Show the passages retrieved for this text."),
    k: int = typer.Option(8, "--k", min=1, max=50),
    embedder: str = EmbedderOpt,
    host: str | None = HostOpt,
    embed_model: str = typer.Option("nomic-embed-text", "--embed-model"),
    dataroot: Path | None = DatarootOpt,
    workspace: Path | None = WorkspaceOpt,
) -> None:
    """Build (or reuse) the retrieval index and print what it holds; --query to test retrieval."""
    from pipeline.authoring.embedders import EmbedderUnavailable
    from pipeline.authoring.generate import build_index
    from pipeline.authoring.index import IndexUnreadable, retrieve
    from pipeline.authoring.workspace import Workspace

    console = Console(highlight=False, soft_wrap=True)
    ws = Workspace.resolve(workspace)
    root = ws.dataroot(dataroot)
    try:
        idx, corpus = build_index(ws, embedder, host, embed_model, root if root.is_dir() else None)
    except (EmbedderUnavailable, IndexUnreadable) as e:
        _fail_escaped(Console(stderr=True, highlight=False, soft_wrap=True), str(e))
    md = idx.metadata
    console.print(f"index {ws.index_dir}: {len(corpus)} passages, embedder {md.get('embedder')}, "
                  f"corpus sha256 {md.get('corpus_sha256', '')[:12]}, "
                  f"{'rebuilt' if idx.rebuilt else 'up to date'}")
    for s in corpus.skipped:
        console.print(f"  skipped: {s}", markup=False)
    if query:
        for h in retrieve(idx, query, k_knowledge=k):
            console.print(f"{h.distance:.3f}  {h.passage.id}  layers={list(h.passage.layers)}",
                          markup=False)


@app.command(epilog=CHECKS_EPILOG)
@_guarded("nothing is half-written: the rule is as before or pinned (its .toml is written last; "
          "the labeller refuses a .py that does not match it): re-run the same command")
def pin(
    rule_id: str = typer.Argument(..., help="Id of a rule in rules/ (rules/<id>.py) edited or written by hand."),
    reviewer: str = typer.Option(..., "--reviewer", help="Who reviewed the source (recorded as approved_by)."),
    text: str | None = typer.Option(None, "--text", help="The rule in words (required for a new rule without a .toml; replaces the recorded one otherwise)."),
    rule_set: str | None = typer.Option(None, "--rule-set", help=f"Rule set: {known_sets_text()} (required for a new rule; replaces the recorded one otherwise). Another name is refused."),
    author: str | None = typer.Option(None, "--author", help="Author of a new rule (default: the reviewer)."),
    dataroot: Path | None = typer.Option(None, "--dataroot", help="Trial world (default: the embedded one, generated if missing)."),
    version: str | None = typer.Option(None, "--version", help="Table version for --dataroot."),
    workspace: Path | None = WorkspaceOpt,
) -> None:
    """(Re-)approve a rule in rules/ as it is on disk: the full checks, then a signed approval.

    The labeller refuses a rule whose source no longer matches the sha256 in its .toml, or
    whose approval signature does not verify (a hand re-hash is not an approval). After a
    maintainer has edited and reviewed a rule file, `pin` runs the static check and the
    sandboxed trial (the same as for LLM candidates) on the file's bytes and re-pins exactly
    those bytes, keeping text, rule set and provenance and recording the reviewer, the time
    and the previous hash; the approval is signed with your key (`shift-rules keys`). A new
    hand-written rules/<id>.py without a .toml is pinned with --text and --rule-set. A rule
    that is already approved as it is is left untouched. `shift-label build` then relabels
    only this rule.
    """
    from pipeline.authoring.review import ChecksFailed, ReviewError, pin_rule
    from pipeline.authoring.trial import TrialWorldError
    from pipeline.authoring.workspace import Workspace, WorldMissing
    from pipeline.rulekit.loader import RuleIntegrityError
    from pipeline.rulekit.trust import TrustError

    console = Console(highlight=False, soft_wrap=True)
    ws = Workspace.resolve(workspace)
    try:
        r = pin_rule(ws, rule_id, reviewer=reviewer, text=text, rule_set=rule_set, author=author,
                     dataroot=dataroot, version=version)
    except ChecksFailed as exc:
        _fail_escaped(console, str(exc), EXIT_CHECKS_FAILED)
    except (ReviewError, RuleIntegrityError, TrustError, WorldMissing, TrialWorldError) as exc:
        _fail_escaped(console, str(exc))
    sha = r["sha256"]
    if r["status"] == "unchanged":
        console.print(f"{rule_id}: unchanged (sha256 {sha[:12]}, approval verifies), nothing to pin",
                      markup=False)
    elif r["status"] == "new":
        console.print(f"{rule_id}: new rule pinned, sha256 {sha[:12]}, approved by {reviewer} "
                      "(static check and trial passed; approval signed)", markup=False)
    else:
        prev = r.get("previous_sha256")
        was = f"was {prev[:12]}" if prev else f"same bytes, re-approved: {r['reason']}"
        console.print(f"{rule_id}: pinned sha256 {sha[:12]} ({was}), approved by {reviewer} "
                      "(static check and trial passed; approval signed)", markup=False)


@app.command(epilog=EPILOG)
@_guarded("nothing is half-written (a key file is written whole or not at all): re-run the same "
          "command")
def keys(
    trust_file: Path | None = typer.Option(None, "--trust", help="Trust the approvals of this public key file (ed25519 one-line or PEM): copied into <keys dir>/trusted/."),
    init: bool = typer.Option(False, "--init", help="Create your signing key now (otherwise it is created on your first approval)."),
    workspace: Path | None = WorkspaceOpt,
) -> None:
    """Approval keys: where your signing key lives and which public keys are trusted.

    Approvals (`review --approve`, `pin`) are Ed25519 signatures made with the private key in
    $SHIFT_KEYS_DIR (default ~/.config/shift/keys), outside any workspace. The loader accepts a
    rule only if its approval verifies under a trusted key: the project's maintainer key
    (embedded; the shipped rules), your own, and the .pub files in the keys directory and its
    trusted/ subdirectory. A keys directory inside the git checkout holding the workspace
    (--workspace, $SHIFT_WORKSPACE or the current directory), or inside a workspace with a
    rules/ but no checkout, is refused (--init, --trust fail) and its keys are not listed as
    trusted: the loader ignores them for that workspace's rules.
    """
    import os

    from pipeline.atomic import atomic_write_bytes
    from pipeline.authoring.workspace import Workspace
    from pipeline.rulekit import trust

    console = Console(highlight=False, soft_wrap=True)
    d = trust.keys_dir()
    try:
        # the tree the loader and the approvals keep the keys out of, for this workspace's rules;
        # none where there is neither a rules/ nor a checkout (e.g. run from the home directory)
        rules_dir = Workspace.resolve(workspace).rules_dir
        guard = trust.guarded_root(rules_dir)
        if not rules_dir.is_dir() and not (guard / ".git").exists():
            guard = None
        try:
            trust.check_outside_workspace(d, guard)
            refused = None
        except trust.TrustError as exc:
            refused = exc
        if init:
            signer = trust.local_signer(workspace=guard)
            console.print(f"signing key {signer.key_id}: {signer.path}", markup=False)
        if trust_file is not None:
            if refused is not None:  # a key copied there would be ignored by the loader
                raise refused
            if not Path(trust_file).is_file():
                _fail(console, f"--trust {trust_file}: not a file (pass the .pub file of the key to trust)")
            pub = trust.parse_public(Path(trust_file).read_bytes(), str(trust_file))
            kid = trust.key_id_of(pub)
            dest = d / "trusted" / f"{kid}.pub"
            dest.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
            atomic_write_bytes(dest, trust.format_public(
                pub, f"trusted from {Path(trust_file).name}").encode("utf-8"))
            console.print(f"trusted key {kid}: {dest}", markup=False)
        src = "$SHIFT_KEYS_DIR" if os.environ.get("SHIFT_KEYS_DIR") else "default"
        console.print(f"keys directory: {d} ({src})", markup=False)
        priv = d / trust.SIGNING_KEY_NAME
        if refused is not None:
            console.print(f"keys directory is inside the workspace {guard}: its keys are ignored "
                          "(not trusted, not used to sign); set SHIFT_KEYS_DIR to a directory "
                          "outside it", markup=False)
        elif priv.is_file():
            signer = trust.local_signer(workspace=guard, create=False)
            console.print(f"signing key: {signer.key_id} {priv} (public: {d / trust.SIGNING_PUB_NAME})",
                          markup=False)
        else:
            console.print("signing key: none yet (created on your first approval, or with --init)",
                          markup=False)
        console.print("trusted keys:", markup=False)
        for k in trust.trusted_keys(workspace=guard).values():
            console.print(f"  {k.key_id}  {k.origin}", markup=False)
    except (trust.TrustError, OSError) as exc:
        _fail_escaped(console, str(exc))


if __name__ == "__main__":
    app()
