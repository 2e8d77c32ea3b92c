"""The retrieval corpus: what the LLM may know when it writes a rule, built from the sources.

Nothing here is typed by hand except the map-expansion schema (``map_schema.py``), which the
devkit does not expose in code. The passages come from:

* ``devkit``  — signatures and docstrings of the installed devkit's ``NuScenesMap`` and
  ``NuScenesMapExplorer`` (introspected, so they match the version that is installed);
* ``schema``  — one passage per map-expansion layer (fields, meanings, stop-line types and cues),
  plus the file-format notes;
* ``api``     — the rule-context API rules receive (``pipeline.rulekit.api``, ``.geometry`` and
  ``.signals``: the modules a rule may import), introspected from the code and its docstrings;
* ``rule``    — the approved rules in ``rules/`` (hash-pinned ones only) as worked examples;
* ``mapfacts``— optional: per-location layer counts read from a dataroot's map JSONs.

Each passage has a stable id, a source tag and the map layers it mentions; the corpus hash covers
all of it, so the index rebuilds whenever a source changes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import inspect
import json
import re
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.authoring import map_schema

#: Bump when the way passages are written changes (forces a rebuild of every index).
CORPUS_FORMAT = 3
SOURCES = ("devkit", "schema", "api", "rule", "mapfacts")
#: Layer names a passage can be tagged with.
KNOWN_LAYERS = tuple(map_schema.LAYERS)
#: Layers worth tagging from prose: the geometric ones ("line", "polygon", "node") are ordinary words.
_TAGGED_LAYERS = tuple(k for k, v in map_schema.LAYERS.items() if v["kind"] != "geometric")
_LAYER_RE = re.compile(r"\b(" + "|".join(sorted(_TAGGED_LAYERS, key=len, reverse=True)) + r")\b")
_API_MODULES = ("pipeline.rulekit.api", "pipeline.rulekit.geometry", "pipeline.rulekit.signals")
_MAX_PASSAGE_CHARS = 6000
EMBED_CHARS = 600


@dataclass(frozen=True)
class Passage:
    """One retrievable chunk of knowledge."""

    id: str  # e.g. "devkit:NuScenesMap.get_records_in_patch", "schema:stop_line"
    source: str  # one of SOURCES
    title: str
    text: str
    layers: tuple[str, ...] = ()
    ref: str = ""  # where it came from (module path, file path)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def embed_text(self) -> str:
        """What gets embedded: the title and the lead of the text, where a passage says what it
        is about (MiniLM reads at most 256 tokens anyway; shorter is faster to index)."""
        return f"{self.title}\n{self.text[:EMBED_CHARS]}"

    @staticmethod
    def from_dict(d: dict) -> Passage:
        return Passage(**{**d, "layers": tuple(d.get("layers", ()))})


@dataclass
class Corpus:
    passages: list[Passage]
    skipped: list[str] = field(default_factory=list)  # sources left out, with the reason

    @property
    def content_hash(self) -> str:
        payload = json.dumps(
            {"format": CORPUS_FORMAT, "passages": [p.to_dict() for p in self.passages]},
            sort_keys=True,
        )
        return hashlib.sha256(payload.encode()).hexdigest()

    def by_id(self) -> dict[str, Passage]:
        return {p.id: p for p in self.passages}

    def __len__(self) -> int:
        return len(self.passages)


def layers_in(text: str) -> tuple[str, ...]:
    return tuple(sorted(set(_LAYER_RE.findall(text))))


def _clip(text: str) -> str:
    return text if len(text) <= _MAX_PASSAGE_CHARS else text[:_MAX_PASSAGE_CHARS] + "\n[...]"


# ----------------------------------------------------------------------------- devkit


def devkit_passages() -> list[Passage]:
    """Public methods of NuScenesMap and NuScenesMapExplorer: signature + docstring."""
    from nuscenes.map_expansion import map_api

    out: list[Passage] = []
    for cls in (map_api.NuScenesMap, map_api.NuScenesMapExplorer):
        cdoc = inspect.getdoc(cls) or ""
        init_sig = _signature(cls.__init__)
        init_doc = inspect.getdoc(cls.__init__) or ""
        text = f"class {cls.__name__}{init_sig}\n{cdoc}\n{init_doc}".strip()
        out.append(Passage(f"devkit:{cls.__name__}", "devkit", f"{cls.__name__} (devkit class)",
                           _clip(text), layers_in(text), f"{cls.__module__}.{cls.__name__}"))
        for name, fn in inspect.getmembers(cls, inspect.isfunction):
            if name.startswith("_") and name != "_get_stop_line_cue":
                continue
            if name.startswith("render"):
                continue  # drawing helpers: no knowledge a rule needs, and they crowd retrieval
            doc = inspect.getdoc(fn) or "(no docstring)"
            text = f"{cls.__name__}.{name}{_signature(fn)}\n{doc}"
            out.append(Passage(f"devkit:{cls.__name__}.{name}", "devkit",
                               f"{cls.__name__}.{name}", _clip(text), layers_in(text),
                               f"{cls.__module__}.{cls.__name__}.{name}"))
    return out


def _signature(fn) -> str:
    try:
        return str(inspect.signature(fn))
    except (TypeError, ValueError):
        return "(...)"


# ----------------------------------------------------------------------------- schema


def schema_passages() -> list[Passage]:
    out = [Passage("schema:format", "schema", "map-expansion 1.3 file format",
                   map_schema.FORMAT_NOTES, layers_in(map_schema.FORMAT_NOTES),
                   "pipeline/authoring/map_schema.py")]
    for layer, spec in map_schema.LAYERS.items():
        lines = [f"Map layer `{layer}` ({spec['kind']} layer). {spec['about']}", "Fields:"]
        lines += [f"  - {k}: {v}" for k, v in spec["fields"].items()]
        for key, values in spec.get("values", {}).items():
            if isinstance(values, dict):
                lines.append(f"Values of {key}:")
                lines += [f"  - {k}: {v}" for k, v in values.items()]
            else:
                lines.append(f"Values of {key}: {', '.join(values)}")
        lines.append(f"In a rule: {spec['rule_access']}")
        text = "\n".join(lines)
        # The layer a schema passage describes is its first tag, whatever else it mentions.
        tags = tuple(dict.fromkeys((layer, *layers_in(text))))
        out.append(Passage(f"schema:{layer}", "schema", f"map layer {layer}", text, tags,
                           "pipeline/authoring/map_schema.py"))
    return out


# ----------------------------------------------------------------------------- rule-context API


def api_passages() -> tuple[list[Passage], list[str]]:
    out: list[Passage] = []
    skipped: list[str] = []
    for modname in _API_MODULES:
        try:
            mod = importlib.import_module(modname)
        except ImportError as e:
            skipped.append(f"{modname}: not importable ({e})")
            continue
        mdoc = inspect.getdoc(mod) or ""
        consts = [
            f"{k} = {v!r}" for k, v in vars(mod).items()
            if k.isupper() and isinstance(v, (str, int, float, tuple))
        ]
        text = f"module {modname}\n{mdoc}" + ("\nConstants:\n" + "\n".join(consts) if consts else "")
        out.append(Passage(f"api:{modname}", "api", f"{modname} (rule interface)", _clip(text),
                           layers_in(text), modname))
        for name, obj in vars(mod).items():
            if name.startswith("_") or getattr(obj, "__module__", None) != modname:
                continue
            if inspect.isclass(obj):
                text = _describe_class(obj)
            elif inspect.isfunction(obj):
                text = f"{name}{_signature(obj)}\n{inspect.getdoc(obj) or ''}"
            else:
                continue
            out.append(Passage(f"api:{modname}.{name}", "api", f"{name} ({modname})",
                               _clip(text), layers_in(text), f"{modname}.{name}"))
    return out, skipped


def _describe_class(cls) -> str:
    parts = [f"class {cls.__name__}", inspect.getdoc(cls) or ""]
    if dataclasses.is_dataclass(cls):
        parts.append("Fields: " + ", ".join(
            f"{f.name}: {f.type if isinstance(f.type, str) else getattr(f.type, '__name__', f.type)}"
            for f in dataclasses.fields(cls)))
    for name, member in vars(cls).items():
        if name.startswith("_"):
            continue
        fn = member.fget if isinstance(member, property) else member
        if inspect.isfunction(fn):
            kind = "property " if isinstance(member, property) else ""
            parts.append(f"{kind}{cls.__name__}.{name}{'' if kind else _signature(fn)}: "
                         f"{inspect.getdoc(fn) or ''}")
    return "\n".join(p for p in parts if p)


# ----------------------------------------------------------------------------- approved rules


def rule_passages(rules_dir: Path) -> tuple[list[Passage], list[str]]:
    """Approved rules as examples: only files the labeller's own loader accepts (content hash
    and a trusted approval signature), so a hand re-hashed rule never reaches the prompt."""
    from pipeline.rulekit.loader import RuleIntegrityError, load_rule, trusted_keys_for

    out: list[Passage] = []
    skipped: list[str] = []
    if not rules_dir.is_dir():
        return out, [f"{rules_dir}: no rules directory"]
    keys = trusted_keys_for(rules_dir)  # once, not per rule
    for py in sorted(rules_dir.glob("*.py")):
        if py.name.startswith("_"):
            continue
        try:
            rule = load_rule(py, keys=keys)
        except (RuleIntegrityError, OSError, UnicodeDecodeError) as e:
            skipped.append(f"{py.name}: not an approved rule ({e})")
            continue
        try:
            code = rule.source.decode()
        except UnicodeDecodeError:
            skipped.append(f"{py.name}: not UTF-8")
            continue
        body = (f"Example rule `{rule.id}` (rule set {rule.rule_set}): {rule.text}\n"
                f"```python\n{code}\n```")
        out.append(Passage(f"rule:{rule.id}", "rule", f"approved rule {rule.id}", _clip(body),
                           layers_in(code), str(py.name)))
    return out, skipped


# ----------------------------------------------------------------------------- map facts


def mapfacts_passages(dataroot: Path | None) -> tuple[list[Passage], list[str]]:
    """Per-location counts of layers and stop-line types from ``maps/expansion/*.json``; an
    unreadable map is listed as skipped (the trial world's loader reports it with the fix)."""
    if dataroot is None:
        return [], []
    out: list[Passage] = []
    skipped: list[str] = []
    for path in sorted((Path(dataroot) / "maps" / "expansion").glob("*.json")):
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            skipped.append(f"{path}: unreadable map, no map facts from it ({type(e).__name__}: {e})")
            continue
        if not isinstance(data, dict):
            skipped.append(f"{path}: not a map expansion file (a JSON object), no map facts from it")
            continue
        counts = {k: len(v) for k, v in data.items() if isinstance(v, list)}
        stop_types = Counter(r.get("stop_line_type") for r in data.get("stop_line", []))
        n_inter = sum(bool(r.get("is_intersection")) for r in data.get("road_segment", []))
        text = (f"Map {path.stem} (version {data.get('version')}): layer record counts "
                + ", ".join(f"{k}={v}" for k, v in sorted(counts.items()) if v)
                + f". stop_line types: {dict(sorted(stop_types.items(), key=str))}. "
                + f"road_segment with is_intersection=True: {n_inter}.")
        out.append(Passage(f"mapfacts:{path.stem}", "mapfacts", f"facts of map {path.stem}",
                           text, layers_in(text), f"maps/expansion/{path.name}"))
    return out, skipped


def build_corpus(rules_dir: Path, dataroot: Path | None = None,
                 sources: Iterable[str] = ("devkit", "schema", "api", "rule")) -> Corpus:
    """Build the corpus from the installed devkit, the schema table, the rule API and rules/."""
    sources = tuple(sources)
    unknown = set(sources) - set(SOURCES)
    if unknown:
        raise ValueError(f"unknown corpus sources {sorted(unknown)}; known: {SOURCES}")
    passages: list[Passage] = []
    skipped: list[str] = []
    if "devkit" in sources:
        passages += devkit_passages()
    if "schema" in sources:
        passages += schema_passages()
    if "api" in sources:
        p, s = api_passages()
        passages += p
        skipped += s
    if "rule" in sources:
        p, s = rule_passages(Path(rules_dir))
        passages += p
        skipped += s
    if "mapfacts" in sources:
        p, s = mapfacts_passages(dataroot)
        passages += p
        skipped += s
    ids = Counter(p.id for p in passages)
    dup = [i for i, n in ids.items() if n > 1]
    if dup:
        raise ValueError(f"duplicate passage ids in the corpus: {dup}")
    return Corpus(passages, skipped)
