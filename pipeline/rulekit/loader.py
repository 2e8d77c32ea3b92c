"""Rule files: the on-disk format, the hash-checked loader and the atomic writer.

Format (shared with the LLM authoring tool, which writes the same on approval)::

    rules/<rule_id>.py     module docstring (semantics, known limits) and
                           ``def check(ctx: RuleContext) -> np.ndarray`` (bool [K])
    rules/<rule_id>.toml   id = "<rule_id>"
                           text = "<natural-language rule>"
                           rule_set = "drivability" | "stop" | "generated"
                                      (pipeline.rulekit.rule_sets: the known sets)
                           sha256 = "<hex sha256 of the .py file bytes>"
                           [provenance]
                           source = "shipped" | "llm" | "hand-written"
                                    (hand-written: a new rule `shift-rules pin` approved)
                           author = "..."
                           approved_by = "..."
                           approved_at = "2025-01-01T00:00:00Z"   # ISO 8601, UTC
                           model = "..."          # optional (llm)
                           candidate_id = "..."   # optional (llm)

                           [approval]             # written by shift-rules, see trust.py
                           scheme = "ed25519-v1"
                           key_id = "<16 hex>"
                           signed = ["id", "sha256", ...]
                           signature = "<base64 Ed25519 signature>"

Only rules whose ``.py`` bytes hash to the pinned ``sha256`` *and* whose ``[approval]``
signature verifies under a trusted key (:mod:`pipeline.rulekit.trust`: the embedded maintainer
key, or the user's keys outside the workspace) are loaded; anything else raises
:class:`RuleIntegrityError` naming the file and the fix. Re-hashing an edited rule into its
``.toml`` by hand is therefore refused: a checksum is not an approval. The registry (timm style) is simply
``{rule.id: rule}`` over :func:`load_rules` (see :func:`registry`).
"""

from __future__ import annotations

import ast
import hashlib
import json
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.atomic import atomic_write_bytes
from pipeline.rulekit.api import RuleContext
from pipeline.rulekit.rule_sets import UnknownRuleSet, check_rule_set

#: The repository's ``rules/`` directory (editable install / source checkout).
DEFAULT_RULES_DIR: Path = Path(__file__).resolve().parents[2] / "rules"

RULE_ID_PATTERN = re.compile(r"^[a-z][a-z0-9_]{0,63}$")
REQUIRED_KEYS: tuple[str, ...] = ("id", "text", "rule_set", "sha256")
REQUIRED_PROVENANCE: tuple[str, ...] = ("source", "author", "approved_by", "approved_at")
FIX_HINT = ("re-approve it after the full checks with `shift-rules pin {rid} --reviewer NAME` "
            "(candidates: `shift-rules review`), or restore it (`git checkout rules/`)")


class RuleIntegrityError(RuntimeError):
    """A rule file pair is missing, corrupt, or its content hash does not match its metadata."""


class RuleOutputError(RuntimeError):
    """A rule's ``check`` returned something other than a bool array of shape [K]."""


@dataclass(frozen=True)
class LoadedRule:
    """One approved, hash-verified rule. Its code is *not* imported here: rule code only ever
    runs in a confined process (:mod:`pipeline.confine`); ``source`` is the verified bytes.

    Attributes:
        id: rule id (file stem). text: the natural-language rule. rule_set: a known set
        (:mod:`pipeline.rulekit.rule_sets`), e.g. ``"stop"``.
        sha256: hex digest of the ``.py`` bytes (verified at load). path: the ``.py`` file.
        source: the verified bytes. provenance: the ``[provenance]`` table.
        doc: the module docstring (semantics and known limits), read with ``ast`` (not run).
    """

    id: str
    text: str
    rule_set: str
    sha256: str
    path: Path
    source: bytes = field(repr=False, compare=False, default=b"")
    provenance: dict = field(default_factory=dict)
    doc: str = ""

    def to_source(self):
        """The :class:`pipeline.confine.RuleSource` the confined executor runs."""
        from pipeline.confine import RuleSource

        return RuleSource(self.id, self.source, self.sha256)


def _integrity(path: Path, problem: str) -> RuleIntegrityError:
    return RuleIntegrityError(f"rule file {path}: {problem}; {FIX_HINT.format(rid=Path(path).stem)}.")


def read_meta(toml_path: Path) -> dict:
    """Parse and validate one ``<rule_id>.toml`` (raises RuleIntegrityError)."""
    if not toml_path.is_file():
        raise _integrity(toml_path, "metadata file is missing")
    try:
        meta = tomllib.loads(toml_path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise _integrity(toml_path, f"metadata is not valid TOML ({exc})") from exc
    missing = [k for k in REQUIRED_KEYS if not isinstance(meta.get(k), str) or not meta.get(k)]
    prov = meta.get("provenance")
    if not isinstance(prov, dict):
        missing.append("[provenance]")
    else:
        missing += [f"provenance.{k}" for k in REQUIRED_PROVENANCE if not prov.get(k)]
    if missing:
        raise _integrity(toml_path, f"metadata lacks required keys {missing}")
    return meta


def module_doc(source: bytes) -> str:
    """The module docstring of rule source, parsed (never executed); "" if it does not parse."""
    try:
        return (ast.get_docstring(ast.parse(source)) or "").strip()
    except (SyntaxError, ValueError, RecursionError, MemoryError):
        return ""


def trusted_keys_for(rules_dir: Path) -> dict:
    """The approval keys the loader accepts for ``rules_dir`` (user keys stored inside the
    checkout that holds it are ignored, see :func:`pipeline.rulekit.trust.guarded_root`)."""
    from pipeline.rulekit.trust import guarded_root, trusted_keys

    return trusted_keys(workspace=guarded_root(rules_dir))


def verify_approval(py_path: Path, meta: Mapping, keys: Mapping | None = None):
    """The trusted key that approved ``meta`` (RuleIntegrityError naming the file otherwise)."""
    from pipeline.rulekit.trust import TrustError, verify_meta

    py_path = Path(py_path)
    try:
        return verify_meta(meta, trusted_keys_for(py_path.parent) if keys is None else keys)
    except TrustError as exc:
        raise _integrity(py_path.with_suffix(".toml"), f"not an approval: {exc}") from exc


def load_rule(py_path: Path, *, keys: Mapping | None = None) -> LoadedRule:
    """Read one rule from ``<rule_id>.py`` and its sibling ``.toml``, verifying the hash and the
    approval signature (``keys``: trusted keys, default :func:`trusted_keys_for`)."""
    py_path = Path(py_path)
    rule_id = py_path.stem
    toml_path = py_path.with_suffix(".toml")
    if not py_path.is_file():
        raise _integrity(py_path, "rule code file is missing")
    meta = read_meta(toml_path)
    if meta["id"] != rule_id:
        raise _integrity(toml_path, f"metadata id {meta['id']!r} does not match the file name {rule_id!r}")
    source = py_path.read_bytes()
    actual = hashlib.sha256(source).hexdigest()
    if actual != meta["sha256"]:
        raise _integrity(
            py_path,
            f"content hash mismatch: expected sha256 {meta['sha256']} (from {toml_path.name}), "
            f"actual {actual}; the rule was changed after approval",
        )
    verify_approval(py_path, meta, keys)
    try:
        check_rule_set(meta["rule_set"])
    except UnknownRuleSet as exc:
        raise RuleIntegrityError(
            f"rule file {toml_path}: {exc}; put it in a known set with `shift-rules pin {rule_id} "
            "--reviewer NAME --rule-set SET` (it re-runs the full checks and signs the new set)") from None
    return LoadedRule(
        id=rule_id,
        text=meta["text"],
        rule_set=meta["rule_set"],
        sha256=actual,
        path=py_path,
        source=source,
        provenance=dict(meta["provenance"]),
        doc=module_doc(source),
    )


def available_rule_ids(rules_dir: Path) -> list[str]:
    """Ids of all rule files (``*.py`` not starting with ``_``) in ``rules_dir``, sorted."""
    return sorted(p.stem for p in Path(rules_dir).glob("*.py") if not p.name.startswith("_"))


def load_rules(rules_dir: Path = DEFAULT_RULES_DIR, select: Sequence[str] | None = None) -> list[LoadedRule]:
    """Load (and hash-verify) the rules of ``rules_dir``, all or the ``select``ed ids, in order.

    Raises:
        FileNotFoundError: ``rules_dir`` does not exist.
        RuleIntegrityError: a selected rule is unknown, lacks or has corrupt metadata, has an id
            mismatch, its code hash differs from the pinned one, or its approval signature does
            not verify under a trusted key (:mod:`pipeline.rulekit.trust`), or its ``rule_set`` is not
            a known set (:mod:`pipeline.rulekit.rule_sets`). An orphan ``.toml`` with no
            ``.py`` is refused too (a rule whose code went missing must not vanish silently).
    """
    rules_dir = Path(rules_dir)
    if not rules_dir.is_dir():
        raise FileNotFoundError(f"rules directory {rules_dir} does not exist; pass --rules DIR")
    ids = available_rule_ids(rules_dir)
    if select is None:
        orphans = sorted(p.stem for p in rules_dir.glob("*.toml") if p.stem not in ids)
        if orphans:
            raise _integrity(rules_dir / f"{orphans[0]}.py", "rule code file is missing (metadata exists)")
        wanted = ids
    else:
        wanted = list(dict.fromkeys(select))
        unknown = [r for r in wanted if r not in ids]
        if unknown:
            raise RuleIntegrityError(
                f"unknown rule id(s) {unknown} in {rules_dir}; available: {ids}"
            )
    keys = trusted_keys_for(rules_dir)
    return [load_rule(rules_dir / f"{rule_id}.py", keys=keys) for rule_id in wanted]


def registry(rules: Sequence[LoadedRule]) -> dict[str, LoadedRule]:
    """The rule registry: ``{rule.id: rule}`` in load order."""
    return {r.id: r for r in rules}


def run_rule(rule: LoadedRule, ctx: RuleContext) -> np.ndarray:
    """``rule`` on one context, in its confined process (:func:`pipeline.rulekit.execute.label_sample`).

    Returns bool [K]; raises RuleOutputError naming the rule when the rule fails or returns
    anything but a numpy bool array of shape [K] (validated in the confined process and again,
    byte by byte, here).
    """
    from pipeline.rulekit.execute import label_sample

    return label_sample([rule], ctx)[rule.id]


# ------------------------------------------------------------------------------------ writing


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        # A JSON string literal is a valid TOML basic string (same escapes).
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dumps_toml(meta: Mapping) -> str:
    """Tiny TOML writer: top-level scalars/lists first, then one level of tables."""
    lines, tables = [], []
    for key, value in meta.items():
        if value is None:
            continue
        if isinstance(value, Mapping):
            tables.append((key, value))
        else:
            lines.append(f"{key} = {_toml_value(value)}")
    for name, table in tables:
        lines.append("")
        lines.append(f"[{name}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in table.items() if v is not None]
    return "\n".join(lines) + "\n"


def write_rule(rules_dir: Path, rule_id: str, code: str | bytes, meta: Mapping, *,
               signer=None) -> Path:
    """Approve a rule: write ``<rule_id>.py`` (exactly ``code``'s bytes) and a signed
    ``<rule_id>.toml`` atomically.

    ``meta`` holds ``text``, ``rule_set`` and ``provenance`` (``source``, ``author``,
    ``approved_by``, optional ``approved_at`` (defaults to now, UTC), ``model``,
    ``candidate_id``); ``id``, ``sha256`` and ``[approval]`` are filled in here, the approval
    signed by ``signer`` (default: the local key, :func:`pipeline.rulekit.trust.local_signer`,
    created on first use outside the workspace). Callers are the approval paths
    (``shift-rules review --approve``, ``shift-rules pin``), which run the full checks first.
    A ``.py`` that already holds these bytes is not rewritten. The ``.toml`` is written last: a
    crash in between leaves a hash mismatch that the loader refuses, never a rule that runs
    unapproved code. Returns the ``.py`` path.
    """
    from datetime import UTC, datetime

    from pipeline.rulekit.trust import guarded_root, local_signer, sign_meta

    if not RULE_ID_PATTERN.match(rule_id):
        raise ValueError(f"invalid rule id {rule_id!r}: use lowercase letters, digits and _ (start with a letter)")
    rules_dir = Path(rules_dir)
    data = code.encode("utf-8") if isinstance(code, str) else bytes(code)
    prov = dict(meta.get("provenance", {}))
    prov.setdefault("approved_at", datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"))
    missing = [k for k in REQUIRED_PROVENANCE if not prov.get(k)]
    if missing or not meta.get("text") or not meta.get("rule_set"):
        raise ValueError(f"rule metadata lacks {missing or ['text/rule_set']}")
    rule_set = check_rule_set(meta["rule_set"])  # UnknownRuleSet (a ValueError) names the known sets
    first = (*REQUIRED_PROVENANCE, "model", "candidate_id")
    full = {
        "id": rule_id,
        "text": str(meta["text"]),
        "rule_set": rule_set,
        "sha256": hashlib.sha256(data).hexdigest(),
        "provenance": {k: prov[k] for k in first if k in prov}
        | {k: v for k, v in prov.items() if k not in first},
    }
    if signer is None:
        signer = local_signer(workspace=guarded_root(rules_dir))
    full["approval"] = sign_meta(full, signer)
    rules_dir.mkdir(parents=True, exist_ok=True)
    py_path = rules_dir / f"{rule_id}.py"
    if not (py_path.is_file() and py_path.read_bytes() == data):
        atomic_write_bytes(py_path, data)
    atomic_write_bytes(rules_dir / f"{rule_id}.toml", dumps_toml(full).encode("utf-8"))
    return py_path
