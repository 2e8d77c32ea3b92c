"""Human review of candidates: show, re-check after an edit, approve into ``rules/``, reject;
and ``pin`` (re-)approval of hand-written or hand-edited rules in ``rules/``.

Approval binds what was seen:

* a candidate is content-addressed by the sha256 of its ``candidate.py`` bytes; :func:`show`
  displays those bytes (every control / escape / bidi character escaped, see
  :func:`escape_source`) together with that hash, and returns them;
* :func:`approve` reads the bytes once (or takes the very bytes the interactive review
  showed), checks them against ``--sha256`` when given, **re-runs** the static check and the
  sandboxed trial on exactly those bytes (the verdict in ``candidate.json`` is never trusted),
  and writes exactly those bytes to ``rules/`` through ``write_rule``, which signs the approval
  (:mod:`pipeline.rulekit.trust`); the result is re-loaded through the labeller's verifying
  loader;
* :func:`pin_rule` does the same for a rule edited or written by hand in ``rules/``.

``shift-label build`` then relabels only that rule (its sha256 is new).
"""

from __future__ import annotations

import getpass
import hashlib
import os
import re
import shlex
import subprocess
from pathlib import Path

from rich.console import Console
from rich.panel import Panel
from rich.syntax import Syntax
from rich.table import Table

from pipeline.authoring.candidates import (
    Candidate,
    CandidateError,
    CandidateStore,
    checks_passed,
    slugify,
)
from pipeline.authoring.generate import GenerateConfig, check_and_trial
from pipeline.authoring.sandbox import SandboxLimits
from pipeline.authoring.static_check import errors
from pipeline.authoring.trial import TrialWorld
from pipeline.authoring.workspace import DEFAULT_DATAROOT, DEFAULT_VERSION, Workspace, ensure_world
from pipeline.confine import escape_text
from pipeline.rulekit.rule_sets import KNOWN_RULE_SETS, NEW_RULE_SET, UnknownRuleSet, check_rule_set

REVIEWABLE = ("pending", "failed")
#: The trial every approval re-runs (``GenerateConfig``'s defaults): not taken from the
#: editable record, so a record cannot shrink it.
APPROVAL_SCENES, APPROVAL_PER_SCENE = GenerateConfig.trial_scenes, GenerateConfig.trial_per_scene
MIN_SHA_PREFIX = 8


class ReviewError(RuntimeError):
    pass


class ChecksFailed(ReviewError):
    """The rule code did not pass the static check or the trial; nothing was approved (the
    CLI exits 1 for this, 2 for other refusals)."""


def default_reviewer() -> str:
    try:
        return os.environ.get("SHIFT_REVIEWER") or getpass.getuser()
    except (KeyError, OSError):  # no passwd entry in some containers
        return "unknown"


def default_rule_id(c: Candidate) -> str:
    rid = slugify(c.rule_text, 40)
    return rid if rid[:1].isalpha() else f"rule_{rid}"[:40]


def _decode(data: bytes, what: str) -> str:
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ReviewError(f"{what} is not valid UTF-8 ({e}); fix the file") from e


def recheck(store: CandidateStore, ws: Workspace, c: Candidate, *, by: str,
            limits: SandboxLimits | None = None, dataroot: Path | None = None,
            version: str | None = None) -> Candidate:
    """Re-run the static check and the trial on ``candidate.py`` (after an edit)."""
    data, digest = store.read_code(c.id)
    code = _decode(data, str(store.code_path(c.id)))
    tw = c.trial_world or {}
    root = dataroot or ws.dataroot(tw.get("dataroot"))
    ver = version or tw.get("version") or DEFAULT_VERSION

    ensure_world(root, ver, is_default=dataroot is None
                 and tw.get("dataroot", str(DEFAULT_DATAROOT)) == str(DEFAULT_DATAROOT))
    world = TrialWorld(root, ver, int(tw.get("scenes", 3)), int(tw.get("per_scene", 3)),
                       split=tw.get("split"))
    edited = digest != c.code_sha256
    findings, trial = check_and_trial(code, world, ws.rules_dir, limits or SandboxLimits(),
                                      store.png_path(c.id))
    c.set_code(code, [f.to_dict() for f in findings], trial)
    c.status = "pending" if c.passed else "failed"
    c.log("edited-rechecked" if edited else "rechecked", by, status=c.status, sha256=digest)
    store.save(c)
    return c


def approval_world(ws: Workspace, dataroot: Path | None = None,
                   version: str | None = None) -> TrialWorld:
    """The trial world an approval (or a pin) re-runs the trial on: ``dataroot``/``version``
    when given, else the workspace's embedded world (generated if missing); never the record's."""
    root = ws.dataroot(dataroot)
    ver = version or DEFAULT_VERSION
    ensure_world(root, ver, is_default=dataroot is None)
    return TrialWorld(root, ver, APPROVAL_SCENES, APPROVAL_PER_SCENE)


def check_sha_prefix(expect: str, digest: str, what: str) -> None:
    """``expect`` (a prefix of at least 8 hex digits, as shown by review) must match ``digest``."""
    e = expect.strip().lower()
    if len(e) < MIN_SHA_PREFIX or any(ch not in "0123456789abcdef" for ch in e):
        raise ReviewError(f"--sha256 takes at least {MIN_SHA_PREFIX} hex digits of the sha256 "
                          "that `shift-rules review <id>` showed")
    if not digest.startswith(e):
        raise ReviewError(f"{what} now has sha256 {digest[:16]}..., not the {e[:16]}... you "
                          "approved: it changed after it was shown; nothing approved. Review it "
                          "again (`shift-rules review <id>`) and approve what it shows")


def full_check(code: str, world: TrialWorld, rules_dir: Path,
               limits: SandboxLimits | None) -> tuple[list, dict, bool]:
    """The static check and the sandboxed trial (the same ``check_and_trial`` generate uses)
    on ``code``, and the verdict (:func:`~pipeline.authoring.candidates.checks_passed`)."""
    findings, trial = check_and_trial(code, world, rules_dir, limits or SandboxLimits(), None)
    return findings, trial, checks_passed(code, [f.to_dict() for f in findings], trial)


def _known_set(name: str, flag: str) -> str:
    """``name`` if it is a known rule set (:func:`~pipeline.rulekit.rule_sets.check_rule_set`),
    else ReviewError naming the known sets (the CLI: one ``error:`` line, exit 2)."""
    try:
        return check_rule_set(name)
    except UnknownRuleSet as exc:
        raise ReviewError(f"{flag}: {exc}; nothing approved") from None


def _failure(findings: list, trial: dict) -> str:
    bad = errors(findings)
    head = "; ".join(escape_text(str(f)) for f in bad[:4]) or "no error findings"
    return f"{len(bad)} error finding(s), trial ok={bool(trial.get('ok'))}: {head}"


def approve(store: CandidateStore, ws: Workspace, cid: str, *, reviewer: str,
            rule_id: str | None = None, rule_set: str | None = None,
            replace: bool = False, expect_sha256: str | None = None,
            code: bytes | None = None, rule_text: str | None = None,
            limits: SandboxLimits | None = None,
            dataroot: Path | None = None, version: str | None = None) -> Path:
    """Approve candidate ``cid`` into ``rules/``.

    The candidate's bytes are ``code`` (the bytes the interactive review displayed) or
    ``candidate.py`` read once now; with ``expect_sha256`` (what `review` showed) they must
    match it. The static check and the trial are re-run on exactly these bytes, and exactly
    these bytes are written and signed, with ``rule_text`` (the text the interactive review
    displayed; default the record's) and ``rule_set`` (a known set,
    :mod:`pipeline.rulekit.rule_sets`; default :data:`~pipeline.rulekit.rule_sets.NEW_RULE_SET`,
    refused before any check when unknown). Raises ReviewError (nothing written) otherwise.
    """
    from pipeline.rulekit.loader import RULE_ID_PATTERN, load_rules, write_rule

    c = store.load(cid)
    if c.status not in REVIEWABLE:
        raise ReviewError(f"candidate {cid} is already {c.status}; nothing to approve")
    rset = _known_set(rule_set, "--rule-set") if rule_set is not None else NEW_RULE_SET
    if code is None:
        data, digest = store.read_code(cid)
    else:
        data = bytes(code)
        digest = hashlib.sha256(data).hexdigest()
    if expect_sha256 is not None:
        check_sha_prefix(expect_sha256, digest, f"candidate {cid}'s candidate.py")
    if digest != c.code_sha256:
        raise ReviewError(f"candidate {cid}: candidate.py changed since it was checked; re-check "
                          f"it first: `shift-rules review {cid} --recheck`")
    text = _decode(data, f"candidate {cid}'s candidate.py")
    rid = rule_id or default_rule_id(c)
    if not RULE_ID_PATTERN.match(rid):
        raise ReviewError(f"invalid rule id {rid!r}: lowercase letters, digits and _, starting "
                          "with a letter (pass --rule-id)")
    target = ws.rules_dir / f"{rid}.py"
    if target.exists() and not replace:
        raise ReviewError(f"rules/{rid}.py already exists; choose another --rule-id or pass "
                          "--replace to supersede it")
    # The verdict is recomputed here, on these bytes: the record's findings/trial are a report.
    findings, trial, passed = full_check(text, approval_world(ws, dataroot, version),
                                         ws.rules_dir, limits)
    c.set_code(text, [f.to_dict() for f in findings], trial)  # the record now reports these bytes
    if not passed:
        c.status = "failed"
        c.log("approval-refused", reviewer, sha256=digest, reason="checks failed at approval")
        store.save(c)
        raise ChecksFailed(f"candidate {cid} did not pass its checks, re-run at approval on sha256 "
                          f"{digest[:16]} ({_failure(findings, trial)}); fix it with "
                          f"`shift-rules review {cid}` (edit) or reject it")
    meta = {
        "text": rule_text if rule_text is not None else c.rule_text,
        "rule_set": rset,
        "provenance": {
            "source": "llm",
            "author": f"{c.llm.get('model', '?')} via shift-rules generate",
            "approved_by": reviewer,
            "model": c.llm.get("model", ""),
            "candidate_id": c.id,
        },
    }
    path = write_rule(ws.rules_dir, rid, data, meta)
    loaded = load_rules(ws.rules_dir, select=[rid])[0]  # the labeller's own verifying path
    if loaded.sha256 != digest:  # someone replaced the file in between: do not record it
        raise ReviewError(f"rules/{rid}.py changed while it was being approved (sha256 "
                          f"{loaded.sha256[:16]}, approved {digest[:16]}); approve it again")
    c.status = "approved"
    c.rule = {"id": rid, "path": f"rules/{path.name}", "sha256": digest,
              "rule_set": loaded.rule_set}
    c.log("approved", reviewer, rule_id=rid, sha256=digest)
    store.save(c)
    return path


def reject(store: CandidateStore, cid: str, *, reviewer: str, reason: str) -> Candidate:
    if not reason or not reason.strip():
        raise ReviewError("a rejection needs a reason: --reason \"...\"")
    c = store.load(cid)
    if c.status not in REVIEWABLE:
        raise ReviewError(f"candidate {cid} is already {c.status}")
    c.status = "rejected"
    c.log("rejected", reviewer, reason=reason.strip())
    store.save(c)
    return c


def edit_in_editor(store: CandidateStore, c: Candidate) -> bool:
    """Open ``candidate.py`` in ``$VISUAL``/``$EDITOR``; True if the file changed."""
    path = store.dir(c.id) / "candidate.py"
    before = path.read_bytes()
    editor = os.environ.get("VISUAL") or os.environ.get("EDITOR") or "vi"
    rc = subprocess.run([*shlex.split(editor), str(path)]).returncode
    if rc != 0:
        raise ReviewError(f"the editor `{editor}` exited with status {rc}; nothing re-checked")
    return path.read_bytes() != before


# --------------------------------------------------------------------------------- pin


class PinError(ReviewError):
    pass


class PinChecksFailed(PinError, ChecksFailed):
    """The rule file fails the static check or the trial: not pinned."""


def _rules_except(rules_dir: Path, rule_id: str, into: Path) -> Path:
    """A copy of ``rules_dir`` without ``rule_id`` (the trial compares a pinned rule with the
    other approved rules; the one being pinned is not approved yet)."""
    import shutil

    out = into / "rules"
    out.mkdir()
    for f in sorted(Path(rules_dir).glob("*")):
        if f.suffix in (".py", ".toml") and f.stem != rule_id and f.is_file():
            shutil.copy2(f, out / f.name)
    return out


def _pin_set(name: str, recorded_in: str | None) -> str:
    """The rule set a pin writes: a known set, else PinError naming the known sets (``recorded_in``:
    the .toml it came from, when not from --rule-set)."""
    try:
        return check_rule_set(name)
    except UnknownRuleSet as exc:
        if recorded_in:
            raise PinError(f"{recorded_in} records an {exc}; pass --rule-set SET to put the rule in "
                           "one; nothing pinned") from None
        raise PinError(f"--rule-set: {exc}; nothing pinned") from None


def pin_rule(ws: Workspace, rule_id: str, *, reviewer: str, text: str | None = None,
             rule_set: str | None = None, author: str | None = None,
             limits: SandboxLimits | None = None, dataroot: Path | None = None,
             version: str | None = None) -> dict:
    """(Re-)approve ``rules/<rule_id>.py`` as it is on disk, after the full checks.

    The ``.py`` bytes are read once; the static check and the sandboxed trial run on them (the
    same ``check_and_trial`` as for candidates); on success exactly those bytes are signed and
    pinned. A rule without a ``.toml`` (written by hand) needs ``text`` and ``rule_set``; the
    rule set must be a known one (:mod:`pipeline.rulekit.rule_sets`), checked before anything
    runs (an existing ``.toml`` in an unknown set needs ``rule_set``). A
    rule whose bytes, text and rule set are already approved under a trusted key is left
    untouched (not rewritten). Returns ``{"status": "unchanged"|"pinned"|"new", "sha256",
    "previous_sha256", "reason"}``; raises PinError (nothing written) otherwise.
    """
    import tempfile

    from pipeline.rulekit.loader import (
        RULE_ID_PATTERN,
        RuleIntegrityError,
        load_rules,
        read_meta,
        trusted_keys_for,
        write_rule,
    )
    from pipeline.rulekit.trust import TrustError, verify_meta

    if not RULE_ID_PATTERN.match(rule_id):
        raise PinError(f"invalid rule id {rule_id!r}: lowercase letters, digits and _, starting "
                       "with a letter")
    rules_dir = ws.rules_dir
    py_path, toml_path = rules_dir / f"{rule_id}.py", rules_dir / f"{rule_id}.toml"
    if not py_path.is_file():
        raise PinError(f"no rule file {py_path}; write it first (or approve a candidate with "
                       "`shift-rules review`)")
    data = py_path.read_bytes()  # once: what is checked is what is pinned
    digest = hashlib.sha256(data).hexdigest()
    if toml_path.is_file():
        try:
            meta = read_meta(toml_path)
        except RuleIntegrityError as exc:
            raise PinError(f"{exc} (to pin it as a new rule, remove {toml_path.name} and pass "
                           "--text and --rule-set)") from exc
        new_text = text or meta["text"]
        new_set = _pin_set(rule_set or meta["rule_set"], toml_path.name if rule_set is None else None)
        reason = "edited"
        if digest == meta["sha256"] and (new_text, new_set) == (meta["text"], meta["rule_set"]):
            try:
                verify_meta(meta, trusted_keys_for(rules_dir))
                return {"status": "unchanged", "sha256": digest, "previous_sha256": digest,
                        "reason": "already approved"}
            except TrustError as exc:
                reason = str(exc)  # same bytes, but not (or no longer) a trusted approval
        prov = {k: v for k, v in meta["provenance"].items()
                if k not in ("approved_at", "previous_sha256")}
        prov["approved_by"] = reviewer
        if digest != meta["sha256"]:
            prov["previous_sha256"] = meta["sha256"]
        status = "pinned"
    else:
        if not (text and text.strip()) or not (rule_set and rule_set.strip()):
            raise PinError(f"{py_path.name} has no {toml_path.name} yet: a new rule needs "
                           "--text \"<the rule in words>\" and --rule-set SET")
        new_text, new_set = text.strip(), _pin_set(rule_set, None)
        prov = {"source": "hand-written", "author": author or reviewer, "approved_by": reviewer}
        status, reason = "new", "new rule"
    code = _decode(data, str(py_path))
    with tempfile.TemporaryDirectory(prefix="shift-pin-") as tmp:
        others = _rules_except(rules_dir, rule_id, Path(tmp))
        findings, trial, passed = full_check(code, approval_world(ws, dataroot, version),
                                             others, limits)
    bad = errors(findings)
    if bad and trial.get("skipped") == "static check failed":
        raise PinChecksFailed(f"{py_path} fails the static checks, not pinned: "
                       + "; ".join(escape_text(str(f)) for f in bad))
    if not passed:
        raise PinChecksFailed(f"{py_path} fails the sandboxed trial, not pinned: {_failure(findings, trial)}")
    write_rule(rules_dir, rule_id, data, {"text": new_text, "rule_set": new_set, "provenance": prov})
    (loaded,) = load_rules(rules_dir, select=[rule_id])
    if loaded.sha256 != digest:
        raise PinError(f"{py_path} changed while it was being pinned; pin it again")
    return {"status": status, "sha256": digest, "reason": reason,
            "previous_sha256": prov.get("previous_sha256")}


# ----------------------------------------------------------------------------- display


_SOURCE_LINES = re.compile(r"(\n|\r(?!\n))")  # Python's line ends: \n, and a lone \r


def escape_source(text: str) -> tuple[str, int]:
    """Source made safe to show, line for line: every character that is not printable
    (control, escape, bidi, zero-width, other line separators, non-ASCII spaces, tab, CR) is
    written ``\\xNN`` / ``\\uNNNN`` (:func:`pipeline.confine.escape_text`). Lines break where
    Python's tokenizer breaks them: at ``\\n``, and after a lone ``\\r`` (shown, then broken),
    so line numbers match findings. Returns the text and how many characters were escaped."""
    out = []
    for i, part in enumerate(_SOURCE_LINES.split(text)):  # odd items: the line ends
        if i % 2 == 0:
            out.append(escape_text(part, len(part)))
        else:
            out.append("\n" if part == "\n" else "\\r\n")
    n = sum(1 for ch in text if ch != "\n" and ch != " " and not ch.isprintable())
    return "".join(out), n


def safe_markup(v, limit: int = 2000) -> str:
    """One untrusted value for a rich markup string: escaped characters (at most ``limit``),
    then escaped markup."""
    from rich.markup import escape

    return escape(escape_text(str(v), limit))


def show(console: Console, store: CandidateStore, c: Candidate) -> bytes:
    """Print the candidate for review and return the exact ``candidate.py`` bytes shown (the
    interactive review approves those bytes). Everything from the record or the code is shown
    escaped: no control or escape character of the candidate reaches the terminal."""
    try:
        data, digest = store.read_code(c.id)
    except CandidateError:
        data, digest = b"", ""
    head = (f"[bold]{safe_markup(c.id)}[/bold]  status: [bold]{safe_markup(c.status)}[/bold]\n"
            f"rule: {safe_markup(c.rule_text)}\nmodel: {safe_markup(c.llm.get('model'))}  attempts: "
            f"{len(c.attempts)}  embedder: {safe_markup(c.retrieval.get('embedder'))}")
    console.print(Panel(head, title="candidate"))
    shown, n_escaped = escape_source(data.decode("utf-8", errors="backslashreplace"))
    if n_escaped:
        console.print(f"[bold yellow]warning:[/bold yellow] candidate.py contains {n_escaped} "
                      "control / escape / bidi / invisible character(s), shown escaped "
                      "(\\xNN, \\uNNNN)")
    console.print(Syntax(shown or "# (no code)", "python", line_numbers=True, word_wrap=True))
    # Not wrapped: the hash and the command are copied from here.
    console.print(f"candidate.py sha256: [bold]{digest or '(missing)'}[/bold]", soft_wrap=True)
    if digest:
        console.print(f"approve exactly this code: shift-rules review {safe_markup(c.id)} --approve "
                      f"--sha256 {digest[:16]}", soft_wrap=True)
    if digest and digest != c.code_sha256:
        console.print("[bold red]candidate.py differs from the code the findings and trial "
                      f"below are about[/bold red] (sha256 {safe_markup(c.code_sha256)[:16]}); re-check "
                      f"it: shift-rules review {safe_markup(c.id)} --recheck", soft_wrap=True)
    if c.findings:
        t = Table(title="static check / sandbox findings (recorded; re-run at approval)")
        for col in ("line", "severity", "code", "message"):
            t.add_column(col)
        for f in c.findings:
            t.add_row(safe_markup(f.get("line", "")), safe_markup(f.get("severity", "")),
                      safe_markup(f.get("code", "")), safe_markup(f.get("message", "")))
        console.print(t)
    else:
        console.print("[green]static check: no findings[/green] (recorded; re-run at approval)")
    tr = c.trial or {}
    if tr.get("per_scene"):
        sb = tr.get("sandbox") or {}
        t = Table(title=f"trial: {safe_markup(tr.get('n_samples'))} samples x "
                        f"{safe_markup(tr.get('n_anchors'))} anchors (sandbox "
                        f"{safe_markup(sb.get('isolation', '?'))}, {safe_markup(sb.get('wall_s', '?'))} s)")
        for col in ("scene", "location", "samples", "fraction compliant"):
            t.add_column(col)
        for scene, d in tr["per_scene"].items():
            fc = d.get("fraction_compliant")
            t.add_row(safe_markup(scene), safe_markup(d.get("location", "")), safe_markup(d.get("samples")),
                      "-" if not isinstance(fc, int | float) else f"{fc:.3f}")
        console.print(t)
    if tr.get("agreement"):
        t = Table(title="agreement with approved rules (samples where either is active)")
        for col in ("rule", "overlap samples", "agreement"):
            t.add_column(col)
        for rid, d in tr["agreement"].items():
            a = d.get("agreement")
            t.add_row(safe_markup(rid), safe_markup(d.get("overlap_samples")),
                      "-" if not isinstance(a, int | float) else f"{a:.3f}")
        console.print(t)
    elif tr.get("skipped"):
        console.print(f"trial: not run ({safe_markup(tr['skipped'])})")
    png = store.png_path(c.id)
    if png.is_file():
        console.print(f"trial scene drawn: {safe_markup(png)}")
    return data


def interactive(console: Console, store: CandidateStore, ws: Workspace,
                limits: SandboxLimits | None = None, only: str | None = None) -> int:
    """Walk the reviewable candidates (or just ``only``); returns the number of decisions."""
    from rich.prompt import Prompt

    todo = [c for c in store.list(REVIEWABLE) if only is None or c.id == only]
    if not todo:
        console.print("no pending candidates; create one with `shift-rules generate \"<rule>\"`")
        return 0
    decided = 0
    for c in todo:
        while True:
            shown = show(console, store, c)  # approval pins exactly these bytes
            choice = Prompt.ask("[a]pprove, [r]eject, [e]dit in $EDITOR, [s]kip, [q]uit",
                                choices=["a", "r", "e", "s", "q"], default="s", console=console)
            if choice == "q":
                return decided
            if choice == "s":
                break
            try:
                if choice == "a":
                    who = Prompt.ask("reviewer", default=default_reviewer(), console=console)
                    rid = Prompt.ask("rule id", default=default_rule_id(c), console=console)
                    rset = Prompt.ask("rule set", choices=list(KNOWN_RULE_SETS), default=NEW_RULE_SET,
                                      console=console)
                    path = approve(store, ws, c.id, reviewer=who, rule_id=rid, rule_set=rset,
                                   code=shown, rule_text=c.rule_text, limits=limits)
                    console.print(f"[green]approved[/green]: wrote {safe_markup(path)} (sha256 "
                                  f"{hashlib.sha256(shown).hexdigest()[:16]})")
                    decided += 1
                    break
                if choice == "r":
                    reason = Prompt.ask("reason", console=console)
                    reject(store, c.id, reviewer=default_reviewer(), reason=reason)
                    console.print("[yellow]rejected[/yellow]")
                    decided += 1
                    break
                if choice == "e":
                    changed = edit_in_editor(store, c)
                    console.print("re-checking ..." if changed else "unchanged; re-checking anyway")
                    c = recheck(store, ws, c, by=default_reviewer(), limits=limits)
            except (ReviewError, CandidateError) as e:
                console.print(f"[red]{safe_markup(e)}[/red]")
    return decided
