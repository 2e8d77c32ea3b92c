"""What crosses the boundary between the trusted parent and a confined rule process.

Parent -> child (the child trusts the parent): length-prefixed pickles of *plain data only*:
numpy arrays, str/int/float/bool, lists, dicts, and geometries as WKB bytes. No object of the
parent's (no RuleContext, no STRtree, no module) is sent; the child rebuilds the context from
these arrays with the rule kit's own constructors.

Child -> parent (the parent trusts nothing): fixed binary frames, never pickle, never JSON::

    header  = b"SHFR" | kind u8 | seq u32 | length u64        (17 bytes, little endian)
    READY   payload = ASCII layer names separated by "\\n"        (<= 4 KiB)
    LOADED  payload = empty
    FATAL   payload = UTF-8 text                                   (<= 4 KiB)
    RESULT  payload = n status bytes (0 ok / 1 error) | n*K mask bytes (0/1) | error texts
            joined by NUL (UTF-8, <= 64 KiB in all)

:func:`parse_result` validates every byte: status and mask values in {0, 1}, exact lengths, one
error text per failed sample, bounded sizes. Texts are decoded with replacement and shown only
through :func:`escape_text`.
"""

from __future__ import annotations

import pickle
import re
import struct
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

MAGIC_OUT = b"SHFR"
HEADER = struct.Struct("<4sBIQ")
READY, LOADED, FATAL, RESULT = 1, 2, 3, 4
MAX_TEXT = 4096
MAX_ERRORS_BYTES = 65536
MAX_ERROR_CHARS = 300

IN_HEADER = struct.Struct("<4sBQ")
MAGIC_IN = b"SHFI"
INIT, MAP, BATCH, GO = 1, 2, 3, 4


class ProtocolError(RuntimeError):
    """The child sent something that is not a valid frame."""


# ---------------------------------------------------------------------------- parent -> child


def frame_in(kind: int, obj) -> bytes:
    body = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    return IN_HEADER.pack(MAGIC_IN, kind, len(body)) + body


def pack_map(index) -> dict:
    """A MapIndex as plain data: per layer the tokens, WKB geometries and raw records."""
    import shapely

    layers = {}
    for name, layer in index.layers.items():
        layers[name] = {
            "tokens": [str(t) for t in layer.tokens],
            "wkb": [bytes(b) for b in shapely.to_wkb(layer.geoms)] if len(layer.geoms) else [],
            "records": [dict(r) for r in layer.records],
        }
    return {"location": index.location, "layers": layers}


def unpack_map(data: Mapping):
    """Rebuild the MapIndex (STRtrees built here, in the confined process)."""
    import shapely

    from pipeline.rulekit.api import MapIndex
    from pipeline.rulekit.mapindex import make_layer

    layers = {}
    for name, d in data["layers"].items():
        geoms = shapely.from_wkb(np.array(d["wkb"], dtype=object)) if d["wkb"] else []
        layers[name] = make_layer(name, d["tokens"], list(geoms), d["records"])
    return MapIndex(location=data["location"], layers=layers)


def _wkb(geoms) -> list[bytes]:
    import shapely

    arr = np.asarray(geoms, dtype=object)
    return [bytes(b) for b in shapely.to_wkb(arr)] if arr.size else []


def _geoms(wkb: list[bytes]) -> np.ndarray:
    import shapely

    if not wkb:
        return np.empty(0, dtype=object)
    return shapely.from_wkb(np.array(wkb, dtype=object))


class _LazyGeoms:
    """Builds a context's paths / swept footprints on first access (then cached), inside the
    rule process, with the rule kit's own functions from the path points and headings the
    parent sent (bit-identical inputs, so identical geometries). Most rules never touch the
    footprints; sending 415 of them as WKB to every rule process was most of the
    confinement's cost."""

    def __init__(self, name: str) -> None:
        self.name = name

    def __get__(self, obj, objtype=None):
        if obj is None:
            return self
        d = obj.__dict__
        v = d.get("_built_" + self.name)
        if v is None:
            from pipeline.rulekit import geometry as geo

            pts, headings = d["_path_points"], d["_path_headings"]
            if self.name == "paths":
                v = geo.linestrings(pts)
            else:
                size = d["agent"].size
                v = geo.swept_footprints(pts, headings, float(size[1]), float(size[0]))
            v = np.asarray(v, dtype=object)
            v.flags.writeable = False
            d["_built_" + self.name] = v
        return v


def _confined_context_class():
    from pipeline.rulekit.api import RuleContext

    class ConfinedRuleContext(RuleContext):
        """A RuleContext rebuilt from plain data, geometries decoded lazily."""

        footprints = _LazyGeoms("footprints")
        paths = _LazyGeoms("paths")

    return ConfinedRuleContext


_CONTEXT_CLASS = None


def _plain_extras(extras: Mapping) -> dict:
    out = {}
    for k, v in extras.items():
        if isinstance(v, np.ndarray) and v.dtype != object:
            out[str(k)] = np.array(v)
        elif isinstance(v, bool | int | float | str) or v is None:
            out[str(k)] = v
        # anything else (objects) is not plain data and is not sent
    return out


def pack_context(ctx) -> dict:
    """A RuleContext as plain data (arrays, strings, WKB). Paths and footprints are not sent:
    the rule process rebuilds them from the path points and headings (``build_from_parts``
    puts both in ``extras``; for a context made some other way they are derived here the same
    way)."""
    from pipeline.rulekit import geometry as geo

    a, t = ctx.agents, ctx.agent
    pts = ctx.extras.get("path_points")
    headings = ctx.extras.get("path_headings")
    if pts is None or headings is None:
        pts = geo.with_origin(np.asarray(ctx.anchors_global, dtype=float), np.asarray(t.xy, dtype=float))
        headings = geo.point_headings(pts, float(t.yaw))
    agents = {f: np.array(getattr(a, f)) for f in a.__dataclass_fields__ if f != "boxes"}
    agents["instance_tokens"] = [str(x) for x in a.instance_tokens]
    agents["categories"] = [str(x) for x in a.categories]
    agents["boxes"] = _wkb(a.boxes)
    target = {
        "instance_token": str(t.instance_token), "sample_token": str(t.sample_token),
        "category": str(t.category), "xy": np.array(t.xy, dtype=float), "yaw": float(t.yaw),
        "size": np.array(t.size, dtype=float), "speed": float(t.speed),
        "acceleration": float(t.acceleration), "yaw_rate": float(t.yaw_rate),
        "box": _wkb([t.box])[0],
        "history_xy": None if t.history_xy is None else np.array(t.history_xy, dtype=float),
    }
    return {
        "location": str(ctx.location), "drives_on_left": bool(ctx.drives_on_left),
        "agent": target, "agents": agents, "times": np.array(ctx.times, dtype=float),
        "anchors_local": np.array(ctx.anchors_local, dtype=float),
        "anchors_global": np.array(ctx.anchors_global, dtype=float),
        # paths and footprints are rebuilt in the rule process from extras["path_points"] and
        # extras["path_headings"] (see _LazyGeoms), sent once, as build_from_parts stores them
        "extras": {**_plain_extras(ctx.extras), "path_points": np.array(pts, dtype=float),
                   "path_headings": np.array(headings, dtype=float)},
    }


def unpack_context(d: Mapping, map_index):
    """Rebuild the RuleContext inside the rule process (arrays read-only, the footprints and
    paths decoded on first access)."""
    global _CONTEXT_CLASS
    import shapely

    from pipeline.rulekit.api import Agents, TargetAgent

    def ro(x):
        if isinstance(x, np.ndarray):
            x.flags.writeable = False
        return x

    ag = dict(d["agents"])
    ag["instance_tokens"] = np.array(ag["instance_tokens"], dtype=object)
    ag["categories"] = np.array(ag["categories"], dtype=object)
    ag["boxes"] = _geoms(ag["boxes"])
    agents = Agents(**{k: ro(v) for k, v in ag.items()})
    t = dict(d["agent"])
    t["box"] = shapely.from_wkb(t["box"])
    target = TargetAgent(**{k: ro(v) for k, v in t.items()})
    if _CONTEXT_CLASS is None:
        _CONTEXT_CLASS = _confined_context_class()
    ctx = object.__new__(_CONTEXT_CLASS)
    ctx.__dict__.update(
        location=d["location"], drives_on_left=d["drives_on_left"], map=map_index, agent=target,
        agents=agents, times=ro(d["times"]), anchors_local=ro(d["anchors_local"]),
        anchors_global=ro(d["anchors_global"]), extras={k: ro(v) for k, v in d["extras"].items()},
        _path_points=d["extras"]["path_points"], _path_headings=d["extras"]["path_headings"],
    )
    return ctx


# ---------------------------------------------------------------------------- child -> parent


def frame_out(kind: int, seq: int, payload: bytes) -> bytes:
    return HEADER.pack(MAGIC_OUT, kind, seq, len(payload)) + payload


def encode_result(masks: list[np.ndarray | None], errors: list[str | None], k: int) -> bytes:
    """The RESULT payload (see the module docstring)."""
    n = len(masks)
    status = bytes(0 if m is not None else 1 for m in masks)
    body = np.zeros((n, k), dtype=np.uint8)
    for i, m in enumerate(masks):
        if m is not None:
            body[i] = m
    texts, used = [], 0
    for e in errors:
        if e is None:
            continue
        b = e[:MAX_ERROR_CHARS].replace("\x00", " ").encode("utf-8", "replace")
        b = b[: max(0, min(len(b), (MAX_ERRORS_BYTES - used) // max(1, n)))]
        texts.append(b)
        used += len(b) + 1
    return status + body.tobytes() + b"\x00".join(texts)


@dataclass(frozen=True)
class BatchResult:
    """One batch's validated outcome: masks bool [n, K]; ok bool [n]; errors per sample."""

    masks: np.ndarray
    ok: np.ndarray
    errors: list[str | None]


def max_result_bytes(n: int, k: int) -> int:
    """Largest valid RESULT payload: status bytes, masks, error texts and their separators."""
    return n + n * k + MAX_ERRORS_BYTES + n


def parse_result(payload: bytes, n: int, k: int) -> BatchResult:
    """Validate a RESULT payload for a batch of ``n`` samples and ``K`` anchors."""
    if len(payload) < n + n * k or len(payload) > max_result_bytes(n, k):
        raise ProtocolError(f"result of {len(payload)} bytes for {n} samples x {k} anchors")
    status = np.frombuffer(payload, dtype=np.uint8, count=n)
    masks = np.frombuffer(payload, dtype=np.uint8, count=n * k, offset=n).reshape(n, k)
    if status.max(initial=0) > 1 or masks.max(initial=0) > 1:
        raise ProtocolError("result bytes outside {0, 1}")
    failed = int(status.sum())
    tail = payload[n + n * k:]
    texts = tail.split(b"\x00") if failed else []
    if failed and (len(texts) != failed or not all(texts)) or not failed and tail:
        raise ProtocolError(f"{len(texts) if failed else len(tail)} error texts for {failed} failed samples")
    it = iter(texts)
    errors = [escape_text(next(it).decode("utf-8", "replace")) if s else None for s in status]
    ok = status == 0
    out = masks.astype(bool)
    out[~ok] = False
    return BatchResult(out, ok.copy(), errors)


_ERROR_TEXT = re.compile(r"^(?P<type>[A-Za-z_][A-Za-z0-9_.]*): (?P<msg>.*?)(?: \(line (?P<line>\d+)\))?$", re.S)


def split_error(text: str) -> tuple[str, str, int | None]:
    """``(exception type, message, rule line or None)`` of a per-sample error text as the rule
    process writes it (``"ValueError: no agents (line 5)"``); a text of any other form (the
    parent's own "rule process failed: ...") is ``("RuleProcessError", text, None)``."""
    m = _ERROR_TEXT.match(text or "")
    if not m:
        return "RuleProcessError", text or "", None
    return m["type"], m["msg"], int(m["line"]) if m["line"] else None


def escape_text(text: str, limit: int = MAX_ERROR_CHARS) -> str:
    """Untrusted text made safe to show: control, escape, bidi and other non-printable
    characters are written as ``\\xNN``/``\\uNNNN``; at most ``limit`` characters."""
    out = []
    for ch in text[:limit]:
        if ch.isprintable() or ch == " ":
            out.append(ch)
        else:
            out.append(ch.encode("unicode_escape").decode("ascii"))
    return "".join(out)
