"""Rule candidates: everything needed to audit one generated rule, stored atomically.

``<workspace>/data/rule_candidates/<id>/``
    ``candidate.json``  the record (schema below), rewritten atomically on every change
    ``candidate.py``    the current code (what a reviewer edits; hash recorded in the JSON)
    ``trial.png``       a trial scene with compliant / violating anchors drawn

Content addressing: a candidate's code is identified by the sha256 of the ``candidate.py``
bytes (:meth:`CandidateStore.read_code`). ``shift-rules review`` shows those bytes with that
hash, and ``--approve [--sha256 PREFIX]`` pins exactly the bytes it read once, after
re-running the static check and the trial on them. The record's ``findings`` / ``trial`` /
``status`` are a report for the reviewer, never trusted at approval: the record is an editable
file like any other in the workspace.

Statuses: ``pending`` (checks and trial passed, awaiting review), ``failed`` (no attempt
passed; a reviewer may edit and re-check it), ``approved`` (written to ``rules/``),
``rejected`` (with a reason).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path

from pipeline.atomic import atomic_write_bytes

STATUSES = ("pending", "failed", "approved", "rejected")
CANDIDATE_SCHEMA = 1


def utc_now() -> str:
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def slugify(text: str, n: int = 40) -> str:
    s = re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")
    return s[:n].rstrip("_") or "rule"


def checks_passed(code: str, findings: Iterable[Mapping], trial: Mapping) -> bool:
    """The verdict on code: present, no ``error`` finding, and an ok trial."""
    return (bool(code) and not any(f.get("severity") == "error" for f in findings)
            and bool(trial.get("ok")))


class CandidateError(RuntimeError):
    pass


@dataclass
class Candidate:
    id: str
    rule_text: str
    status: str = "pending"
    created_at: str = field(default_factory=utc_now)
    updated_at: str = field(default_factory=utc_now)
    schema: int = CANDIDATE_SCHEMA
    llm: dict = field(default_factory=dict)  # model, host, options, timeout, model details
    retrieval: dict = field(default_factory=dict)  # embedder, corpus hash, passages
    prompt: dict = field(default_factory=dict)  # prompts sha256, initial messages
    attempts: list[dict] = field(default_factory=list)  # per attempt: reply, code, findings, trial
    code: str = ""  # the current code
    code_sha256: str = ""
    findings: list[dict] = field(default_factory=list)  # of the current code
    trial: dict = field(default_factory=dict)  # of the current code
    trial_world: dict = field(default_factory=dict)  # dataroot (relative), version, split, ...
    history: list[dict] = field(default_factory=list)  # review actions
    rule: dict = field(default_factory=dict)  # on approval: id, path, sha256, rule_set

    @property
    def passed(self) -> bool:
        return checks_passed(self.code, self.findings, self.trial)

    def set_code(self, code: str, findings: list[dict], trial: dict) -> None:
        self.code = code
        self.code_sha256 = hashlib.sha256(code.encode()).hexdigest()
        self.findings = findings
        self.trial = trial

    def log(self, action: str, by: str, **extra) -> None:
        self.history.append({"at": utc_now(), "action": action, "by": by, **extra})


#: The JSON type of every field of a stored :class:`Candidate` (lists hold objects).
_FIELD_TYPES: dict[str, type] = {
    "id": str, "rule_text": str, "status": str, "created_at": str, "updated_at": str, "schema": int,
    "llm": dict, "retrieval": dict, "prompt": dict, "attempts": list, "code": str, "code_sha256": str,
    "findings": list, "trial": dict, "trial_world": dict, "history": list, "rule": dict,
}
_LISTS_OF_OBJECTS = ("attempts", "findings", "history")


def _check_record(data) -> None:
    """Raise TypeError naming the first field of a candidate record with the wrong JSON type."""
    if not isinstance(data, dict):
        raise TypeError(f"expected a JSON object, got {type(data).__name__}")
    for name, value in data.items():
        kind = _FIELD_TYPES.get(name)
        if kind is None:
            continue  # an unknown field: Candidate(**data) names it
        if not isinstance(value, kind) or isinstance(value, bool):
            raise TypeError(f"field {name!r} is {type(value).__name__}, expected {kind.__name__}")
        if name in _LISTS_OF_OBJECTS and not all(isinstance(v, dict) for v in value):
            raise TypeError(f"field {name!r} must be a list of objects")
    if "status" in data and data["status"] not in STATUSES:
        raise TypeError(f"field 'status' is {data['status']!r}, expected one of {', '.join(STATUSES)}")


class CandidateStore:
    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def new_id(self, rule_text: str) -> str:
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        h = hashlib.sha256(f"{rule_text}\0{stamp}\0{os.getpid()}".encode()).hexdigest()[:6]
        return f"{stamp}-{slugify(rule_text, 32)}-{h}"

    def dir(self, cid: str) -> Path:
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", cid) or cid.startswith("."):
            raise CandidateError(f"invalid candidate id {cid!r}")
        return self.root / cid

    def save(self, c: Candidate) -> Path:
        if c.status not in STATUSES:
            raise ValueError(f"unknown status {c.status!r}")
        c.updated_at = utc_now()
        d = self.dir(c.id)
        # Code first, then the record that points at it: a crash leaves the old record valid.
        atomic_write_bytes(d / "candidate.py", c.code.encode())
        atomic_write_bytes(d / "candidate.json", (json.dumps(asdict(c), indent=1) + "\n").encode())
        return d

    def load(self, cid: str) -> Candidate:
        path = self.dir(cid) / "candidate.json"
        if not path.is_file():
            known = ", ".join(self.ids()[-5:]) or "none"
            raise CandidateError(f"no candidate {cid!r} in {self.root} (latest: {known}); "
                                 "list them with `shift-rules review --list`")
        try:
            data = json.loads(path.read_text())
            _check_record(data)
            return Candidate(**data)
        except (json.JSONDecodeError, UnicodeDecodeError, TypeError) as e:
            raise CandidateError(f"{path} is corrupt ({e}); regenerate the candidate with "
                                 "`shift-rules generate` or restore the file") from e

    def ids(self) -> list[str]:
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir() if (p / "candidate.json").is_file())

    def list(self, statuses: tuple[str, ...] | None = None) -> list[Candidate]:
        out = []
        for cid in self.ids():
            c = self.load(cid)
            if statuses is None or c.status in statuses:
                out.append(c)
        return out

    def code_path(self, cid: str) -> Path:
        return self.dir(cid) / "candidate.py"

    def read_code(self, cid: str) -> tuple[bytes, str]:
        """The bytes of ``candidate.py`` (read once) and their sha256 hex digest."""
        path = self.code_path(cid)
        try:
            data = path.read_bytes()
        except FileNotFoundError as e:
            raise CandidateError(f"{path} is missing; regenerate the candidate with "
                                 "`shift-rules generate` or restore the file") from e
        return data, hashlib.sha256(data).hexdigest()

    def png_path(self, cid: str) -> Path:
        return self.dir(cid) / "trial.png"
