"""Human review of candidates: show, re-check after an edit, approve into ``rules/``, reject.

Approval is the only way a generated rule reaches ``rules/``: it requires that the current code
(``candidate.py``, hash-checked against the record) passed the static checks and the sandboxed
trial, writes ``rules/<rule_id>.py`` + ``.toml`` through the rule kit's ``write_rule`` (content
hash + provenance) and verifies the result loads through the same hash-checking loader the
labeller uses. ``shift-label build`` then relabels only that rule (its sha256 is new).
"""

from __future__ import annotations

import getpass
import hashlib
import os
import shlex
import subprocess
from pathlib import Path

from rich.console import Console
from rich.panel import Panel
from rich.syntax import Syntax
from rich.table import Table

from pipeline.authoring.candidates import Candidate, CandidateError, CandidateStore, slugify
from pipeline.authoring.generate import check_and_trial
from pipeline.authoring.sandbox import SandboxLimits
from pipeline.authoring.trial import TrialWorld
from pipeline.authoring.workspace import Workspace, ensure_world

REVIEWABLE = ("pending", "failed")
DEFAULT_RULE_SET = "generated"


class ReviewError(RuntimeError):
    pass


def default_reviewer() -> str:
    try:
        return os.environ.get("SHIFT_REVIEWER") or getpass.getuser()
    except (KeyError, OSError):  # no passwd entry in some containers
        return "unknown"


def default_rule_id(c: Candidate) -> str:
    rid = slugify(c.rule_text, 40)
    return rid if rid[:1].isalpha() else f"rule_{rid}"[:40]


def current_code(store: CandidateStore, c: Candidate) -> str:
    return (store.dir(c.id) / "candidate.py").read_text()


def code_changed(store: CandidateStore, c: Candidate) -> bool:
    return hashlib.sha256(current_code(store, c).encode()).hexdigest() != c.code_sha256


def recheck(store: CandidateStore, ws: Workspace, c: Candidate, *, by: str,
            limits: SandboxLimits | None = None, dataroot: Path | None = None,
            version: str | None = None) -> Candidate:
    """Re-run the static check and the trial on ``candidate.py`` (after an edit)."""
    code = current_code(store, c)
    tw = c.trial_world or {}
    root = dataroot or ws.dataroot(tw.get("dataroot"))
    ver = version or tw.get("version") or "v1.0-mini"
    from pipeline.authoring.workspace import DEFAULT_DATAROOT

    ensure_world(root, ver, is_default=dataroot is None
                 and tw.get("dataroot", str(DEFAULT_DATAROOT)) == str(DEFAULT_DATAROOT))
    world = TrialWorld(root, ver, int(tw.get("scenes", 3)), int(tw.get("per_scene", 3)),
                       split=tw.get("split"))
    edited = hashlib.sha256(code.encode()).hexdigest() != c.code_sha256
    findings, trial = check_and_trial(code, world, ws.rules_dir, limits or SandboxLimits(),
                                      store.png_path(c.id))
    c.set_code(code, [f.to_dict() for f in findings], trial)
    c.status = "pending" if c.passed else "failed"
    c.log("edited-rechecked" if edited else "rechecked", by, status=c.status)
    store.save(c)
    return c


def approve(store: CandidateStore, ws: Workspace, cid: str, *, reviewer: str,
            rule_id: str | None = None, rule_set: str | None = None,
            replace: bool = False) -> Path:
    from pipeline.rulekit.loader import RULE_ID_PATTERN, load_rules, write_rule

    c = store.load(cid)
    if c.status not in REVIEWABLE:
        raise ReviewError(f"candidate {cid} is already {c.status}; nothing to approve")
    if code_changed(store, c):
        raise ReviewError(f"candidate {cid}: candidate.py changed since it was checked; re-check "
                          f"it first: `shift-rules review {cid} --recheck`")
    if not c.passed:
        n = sum(f.get("severity") == "error" for f in c.findings)
        raise ReviewError(f"candidate {cid} did not pass its checks ({n} error finding(s), trial "
                          f"ok={bool(c.trial.get('ok'))}); fix it with `shift-rules review {cid}` "
                          "(edit) or reject it")
    rid = rule_id or default_rule_id(c)
    if not RULE_ID_PATTERN.match(rid):
        raise ReviewError(f"invalid rule id {rid!r}: lowercase letters, digits and _, starting "
                          "with a letter (pass --rule-id)")
    target = ws.rules_dir / f"{rid}.py"
    if target.exists() and not replace:
        raise ReviewError(f"rules/{rid}.py already exists; choose another --rule-id or pass "
                          "--replace to supersede it")
    meta = {
        "text": c.rule_text,
        "rule_set": rule_set or DEFAULT_RULE_SET,
        "provenance": {
            "source": "llm",
            "author": f"{c.llm.get('model', '?')} via shift-rules generate",
            "approved_by": reviewer,
            "model": c.llm.get("model", ""),
            "candidate_id": c.id,
        },
    }
    path = write_rule(ws.rules_dir, rid, c.code, meta)
    loaded = load_rules(ws.rules_dir, select=[rid])[0]  # the labeller's own hash-checked path
    c.status = "approved"
    c.rule = {"id": rid, "path": f"rules/{path.name}", "sha256": loaded.sha256,
              "rule_set": loaded.rule_set}
    c.log("approved", reviewer, rule_id=rid, sha256=loaded.sha256)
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


# ----------------------------------------------------------------------------- display


def show(console: Console, store: CandidateStore, c: Candidate) -> None:
    head = (f"[bold]{c.id}[/bold]  status: [bold]{c.status}[/bold]\n"
            f"rule: {c.rule_text}\nmodel: {c.llm.get('model')}  attempts: {len(c.attempts)}  "
            f"embedder: {c.retrieval.get('embedder')}")
    console.print(Panel(head, title="candidate"))
    console.print(Syntax(c.code or "# (no code extracted)", "python", line_numbers=True,
                         word_wrap=True))
    if c.findings:
        t = Table(title="static check / sandbox findings")
        for col in ("line", "severity", "code", "message"):
            t.add_column(col)
        for f in c.findings:
            t.add_row(str(f.get("line", "")), f.get("severity", ""), f.get("code", ""),
                      f.get("message", ""))
        console.print(t)
    else:
        console.print("[green]static check: no findings[/green]")
    tr = c.trial or {}
    if tr.get("per_scene"):
        t = Table(title=f"trial: {tr.get('n_samples')} samples x {tr.get('n_anchors')} anchors "
                        f"(sandbox {tr.get('sandbox', {}).get('isolation', '?')}, "
                        f"{tr.get('sandbox', {}).get('wall_s', '?')} s)")
        for col in ("scene", "location", "samples", "fraction compliant"):
            t.add_column(col)
        for scene, d in tr["per_scene"].items():
            fc = d.get("fraction_compliant")
            t.add_row(scene, d.get("location", ""), str(d.get("samples")),
                      "-" if fc is None else f"{fc:.3f}")
        console.print(t)
    if tr.get("agreement"):
        t = Table(title="agreement with approved rules (samples where either is active)")
        for col in ("rule", "overlap samples", "agreement"):
            t.add_column(col)
        for rid, d in tr["agreement"].items():
            a = d.get("agreement")
            t.add_row(rid, str(d.get("overlap_samples")), "-" if a is None else f"{a:.3f}")
        console.print(t)
    elif tr.get("skipped"):
        console.print(f"trial: not run ({tr['skipped']})")
    png = store.png_path(c.id)
    if png.is_file():
        console.print(f"trial scene drawn: {png}")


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
            show(console, store, c)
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
                    rset = Prompt.ask("rule set", default=DEFAULT_RULE_SET, console=console)
                    path = approve(store, ws, c.id, reviewer=who, rule_id=rid, rule_set=rset)
                    console.print(f"[green]approved[/green]: wrote {path}")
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
                console.print(f"[red]{e}[/red]")
    return decided
