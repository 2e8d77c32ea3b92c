"""Validation of a ``shift-label build`` directory at open: cheap, complete, one line per problem.

    from model.data.validate import validate_artifacts
    summary = validate_artifacts(root, manifest)   # raises ArtifactInvalid

Called by :class:`model.data.ArtifactDataset` (and so by every training and evaluation run)
before anything is read for training. What is checked, against ARTIFACTS.md (schema 1):

* ``manifest.json``: the keys the model relies on and their types (dataset_id, anchors.K,
  rules[].id unique, rule_sets naming known rules, raster.size_px); ``counts.samples`` and
  ``counts.label_rows`` where the manifest has them.
* ``anchors.npy``: the ``.npy`` header only (float32 ``[K, 12, 2]``, K = manifest ``anchors.K``)
  and the file size; ``anchors.json`` (K, sha256) when present.
* ``samples.parquet``: names and Arrow types of every documented column; no nulls in any
  documented column (the file, the column and the first bad row); no NaN in the state columns
  (``velocity``, ``acceleration``, ``yaw_rate``: the build replaces NaN by 0.0); ``sample_idx`` a permutation of ``0..N-1``; ``token`` unique;
  ``role``/``split``/``city`` in their vocabularies; ``gt_class`` in ``[0, K)``; ``future``
  finite; every ``raster_file`` a shard that exists and every ``raster_row`` inside it.
* raster shards (those samples.parquet names): the ``.npy`` header (uint8 ``[n, S, S, 3]`` with
  S = manifest ``raster.size_px``) and the file size against the header, so a truncated shard is
  caught here and not in a DataLoader worker.
* ``labels/``: every part file at ``split=<s>/rule=<r>/*.parquet`` with ``r`` a manifest rule,
  names and types of its columns; its rows: no nulls, ``compliant`` of length K,
  ``n_compliant == sum(compliant)``, an inactive row all-compliant, ``sample_idx`` a sample of
  split ``s`` whose ``token`` matches, and at most one row per (sample, rule).
* ``failures.parquet`` (when present): names and types.

Everything is vectorised (pyarrow / numpy over whole columns; Python loops only over files).
A directory that passed is remembered for the process, keyed by the (path, size, mtime) of its
files, so the several datasets one run opens validate it once.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from model.data.errors import ArtifactInvalid
from model.data.schema import (
    ANCHORS_META_NAME,
    ANCHORS_NAME,
    CITIES,
    FAILURE_TYPES,
    FAILURES_NAME,
    FUTURE_STEPS,
    LABEL_PARTITIONS,
    LABEL_TYPES,
    LABELS_DIR,
    RASTER_CHANNELS,
    RASTERS_DIR,
    REQUIRED_SAMPLE_COLUMNS,
    ROLES,
    SAMPLE_TYPES,
    SAMPLES_NAME,
    SPLITS,
    STATE_COLUMNS,
)

__all__ = ["ArtifactSummary", "validate_artifacts", "npy_header", "clear_cache"]


@dataclass(frozen=True)
class ArtifactSummary:
    """What validation learnt (for callers and tests)."""

    n_samples: int
    num_anchors: int
    raster_px: int
    shard_rows: dict[str, int] = field(default_factory=dict)
    label_rows: dict[str, int] = field(default_factory=dict)  # rule -> rows over all splits


_CACHE: dict[tuple, ArtifactSummary] = {}


def clear_cache() -> None:
    _CACHE.clear()


def _fix(root: Path) -> str:
    return (f"delete {root} and re-run `shift-label build` (a complete directory is never rewritten in place; "
            f"the build reassembles it from its cache)")


def _short(values: Any, n: int = 3) -> str:
    vals = list(values)
    return ", ".join(repr(v) for v in vals[:n]) + (f", ... ({len(vals)} in all)" if len(vals) > n else "")


class _Fail:
    def __init__(self, root: Path) -> None:
        self.root = root

    def __call__(self, path: Path, problem: str) -> ArtifactInvalid:
        return ArtifactInvalid(" ".join(f"{path}: {problem}; {_fix(self.root)}".split()))


# ----------------------------------------------------------------------------- helpers

def npy_header(path: Path) -> tuple[tuple[int, ...], np.dtype, int]:
    """(shape, dtype, data offset) of a ``.npy`` file from its header alone."""
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        else:  # pragma: no cover - numpy itself rejects other versions in read_magic
            raise ValueError(f"unsupported .npy version {version}")
        return tuple(int(s) for s in shape), np.dtype(dtype), f.tell()


def _fmt(t: pa.DataType) -> str:
    """A type as ARTIFACTS.md writes it (float32, list<bool>, fixed_size_list<float32, 24>)."""
    if pa.types.is_fixed_size_list(t):
        return f"fixed_size_list<{_fmt(t.value_type)}, {t.list_size}>"
    if pa.types.is_large_list(t):
        return f"large_list<{_fmt(t.value_type)}>"
    if pa.types.is_list(t):
        return f"list<{_fmt(t.value_type)}>"
    return {"float": "float32", "double": "float64", "halffloat": "float16"}.get(str(t), str(t))


def _type_ok(actual: pa.DataType, expected: pa.DataType) -> bool:
    if pa.types.is_string(expected):
        return pa.types.is_string(actual) or pa.types.is_large_string(actual)
    if pa.types.is_fixed_size_list(expected):
        return (pa.types.is_fixed_size_list(actual) and actual.list_size == expected.list_size
                and actual.value_type == expected.value_type)
    if pa.types.is_list(expected):  # list<bool> (length K): a fixed-size or large list is fine too
        return ((pa.types.is_list(actual) or pa.types.is_large_list(actual) or pa.types.is_fixed_size_list(actual))
                and actual.value_type == expected.value_type)
    return actual == expected


def _check_schema(fail: _Fail, path: Path, schema: pa.Schema, expected: dict[str, pa.DataType],
                  forbidden: tuple[str, ...] = ()) -> None:
    names = schema.names
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise fail(path, f"duplicate columns {dup}")
    missing = [c for c in expected if c not in names]
    if missing:
        raise fail(path, f"lacks the column(s) {missing} of artifact schema 1 (has {names})")
    bad = [f"{c} is {_fmt(schema.field(c).type)}, expected {_fmt(t)}" for c, t in expected.items()
           if not _type_ok(schema.field(c).type, t)]
    if bad:
        raise fail(path, "wrong column type(s): " + "; ".join(bad))
    clash = [c for c in forbidden if c in names]
    if clash:
        raise fail(path, f"holds the partition column(s) {clash}, which come from the directory names")


def _read(fail: _Fail, path: Path, columns: list[str] | None = None) -> pa.Table:
    try:
        return pq.read_table(path, columns=columns)
    except (pa.ArrowException, OSError) as e:
        raise fail(path, f"is not a readable Parquet file ({type(e).__name__}: {e})") from None


def _schema(fail: _Fail, path: Path) -> pa.Schema:
    if not path.is_file():
        raise fail(path, "is missing")
    try:
        return pq.read_schema(path)
    except (pa.ArrowException, OSError) as e:
        raise fail(path, f"is not a readable Parquet file ({type(e).__name__}: {e})") from None


def _no_nulls(fail: _Fail, path: Path, table: pa.Table) -> None:
    nulls = [c for c in table.column_names if table.column(c).null_count]
    if nulls:
        c = table.column(nulls[0])
        first = pc.index(pc.is_null(c), True).as_py()
        raise fail(path, f"null values in column(s) {nulls} (column {nulls[0]}: {c.null_count} null(s), first: row "
                         f"{first}); the contract allows no nulls")


def _np(col: pa.ChunkedArray | pa.Array) -> np.ndarray:
    return col.to_numpy(zero_copy_only=False) if isinstance(col, pa.Array) else col.to_numpy()


def _fingerprint(root: Path) -> tuple:
    items = []
    for dirpath, _dirs, files in os.walk(root):
        for name in files:
            p = os.path.join(dirpath, name)
            try:
                st = os.stat(p)
            except OSError:
                continue
            items.append((os.path.relpath(p, root), st.st_size, st.st_mtime_ns))
    return (str(root.resolve()), tuple(sorted(items)))


# ----------------------------------------------------------------------------- the checks

def validate_artifacts(root: str | Path, manifest: dict[str, Any]) -> ArtifactSummary:
    """Check the whole directory (see the module docstring); raise :class:`ArtifactInvalid`."""
    root = Path(root)
    key = _fingerprint(root)
    hit = _CACHE.get(key)
    if hit is not None:
        return hit
    summary = _Validator(root, manifest).run()
    _CACHE[key] = summary
    return summary


class _Validator:
    def __init__(self, root: Path, manifest: dict[str, Any]) -> None:
        self.root, self.m = root, manifest
        self.fail = _Fail(root)
        self.mpath = root / "manifest.json"

    def run(self) -> ArtifactSummary:
        K, size_px, rule_ids = self._manifest()
        self._anchors(K)
        n, tokens, splits = self._samples(K, size_px)
        label_rows = self._labels(K, rule_ids, n, tokens, splits)
        self._failures()
        return ArtifactSummary(n, K, size_px, self._shard_rows, label_rows)

    # --- manifest.json ----------------------------------------------------------------------
    def _manifest(self) -> tuple[int, int, list[str]]:
        m, f, p = self.m, self.fail, self.mpath
        if not isinstance(m, dict):
            raise f(p, "is not a JSON object")
        if not isinstance(m.get("dataset_id"), str) or not m["dataset_id"]:
            raise f(p, "has no string 'dataset_id'")
        anchors = m.get("anchors")
        if not isinstance(anchors, dict) or not isinstance(anchors.get("K"), int) or isinstance(anchors.get("K"), bool) \
                or anchors["K"] < 1:
            raise f(p, f"'anchors.K' must be a positive integer, got {anchors.get('K') if isinstance(anchors, dict) else anchors!r}")
        rules = m.get("rules", [])
        if not isinstance(rules, list) or not all(isinstance(r, dict) and isinstance(r.get("id"), str) and r["id"]
                                                  for r in rules):
            raise f(p, "'rules' must be a list of {\"id\": str, ...} objects")
        ids = [r["id"] for r in rules]
        if len(set(ids)) != len(ids):
            raise f(p, f"'rules' lists a rule twice: {sorted({i for i in ids if ids.count(i) > 1})}")
        sets = m.get("rule_sets", {})
        if not isinstance(sets, dict) or not all(isinstance(v, list) and all(isinstance(x, str) for x in v)
                                                 for v in sets.values()):
            raise f(p, "'rule_sets' must map names to lists of rule ids")
        unknown = sorted({x for v in sets.values() for x in v} - set(ids))
        if unknown:
            raise f(p, f"'rule_sets' names rules {unknown} that 'rules' does not list")
        raster = m.get("raster")
        size = raster.get("size_px") if isinstance(raster, dict) else None
        if not isinstance(size, int) or isinstance(size, bool) or size < 1:
            raise f(p, f"'raster.size_px' must be a positive integer, got {size!r}")
        counts = m.get("counts", {})
        if not isinstance(counts, dict):
            raise f(p, "'counts' must be an object")
        return anchors["K"], size, ids

    # --- anchors ----------------------------------------------------------------------------
    def _anchors(self, K: int) -> None:
        f, path = self.fail, self.root / ANCHORS_NAME
        if not path.is_file():
            raise f(path, "is missing")
        try:
            shape, dtype, offset = npy_header(path)
        except (ValueError, OSError, SyntaxError) as e:
            raise f(path, f"is not a readable .npy file ({e})") from None
        if dtype != np.float32 or len(shape) != 3 or shape[1:] != (FUTURE_STEPS, 2):
            raise f(path, f"is {dtype} {list(shape)}, expected float32 [K, {FUTURE_STEPS}, 2]")
        if shape[0] != K:
            raise f(path, f"holds K = {shape[0]} anchors but manifest.json says anchors.K = {K}")
        want = offset + int(np.prod(shape)) * dtype.itemsize
        have = path.stat().st_size
        if have != want:
            raise f(path, f"is {have} bytes, its header promises {want} (truncated or padded)")
        meta = self.root / ANCHORS_META_NAME
        if meta.is_file():
            try:
                info = json.loads(meta.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                raise f(meta, f"is not valid JSON ({e})") from None
            if not isinstance(info, dict):
                raise f(meta, "is not a JSON object")
            if "K" in info and info["K"] != K:
                raise f(meta, f"says K = {info['K']!r} but anchors.npy and manifest.json have K = {K}")
            sha = self.m["anchors"].get("sha256")
            if sha and info.get("sha256") and info["sha256"] != sha:
                raise f(meta, "sha256 differs from manifest.json anchors.sha256")

    # --- samples.parquet + raster shards ----------------------------------------------------
    def _samples(self, K: int, size_px: int) -> tuple[int, pa.Array, pa.Array]:
        f, path = self.fail, self.root / SAMPLES_NAME
        _check_schema(f, path, _schema(f, path), SAMPLE_TYPES)
        t = _read(f, path, list(REQUIRED_SAMPLE_COLUMNS))
        _no_nulls(f, path, t)
        extra = [c for c in SAMPLE_TYPES if c not in REQUIRED_SAMPLE_COLUMNS]  # ARTIFACTS.md: no nulls anywhere
        _no_nulls(f, path, _read(f, path, extra))
        for col in STATE_COLUMNS:  # ARTIFACTS.md: NaN is replaced by 0.0 (state_nan_mask records it)
            nan = pc.is_nan(t[col])
            if pc.any(nan).as_py():
                raise f(path, f"column {col} holds NaN in {pc.sum(nan).as_py()} row(s) (first: row "
                              f"{pc.index(nan, True).as_py()}); the contract replaces NaN by 0.0 (state_nan_mask "
                              "records it)")
        n = t.num_rows
        if n == 0:
            raise f(path, "has no rows")
        idx = _np(t["sample_idx"]).astype(np.int64)
        if idx.min() < 0 or idx.max() >= n:
            raise f(path, f"sample_idx must be the row numbers 0..{n - 1}, found values in [{idx.min()}, {idx.max()}]")
        counts = np.bincount(idx, minlength=n)
        if (counts > 1).any():
            dup = np.flatnonzero(counts > 1)
            raise f(path, f"duplicate sample_idx {_short(dup.tolist())} ({int((counts > 1).sum())} values "
                          f"appear more than once; {n} rows)")
        tok = pc.unique(t["token"])
        if len(tok) != n:
            vc = pc.value_counts(t["token"])
            dups = [d["values"] for d in vc.filter(pc.greater(vc.field("counts"), 1)).to_pylist()]
            raise f(path, f"duplicate token(s) {_short(dups)} ({n - len(tok)} extra rows)")
        for col, allowed in (("role", ROLES), ("split", SPLITS), ("city", CITIES)):
            bad = pc.unique(t[col].filter(pc.invert(pc.is_in(t[col], pa.array(allowed))))).to_pylist()
            if bad:
                raise f(path, f"column {col} has value(s) {_short(bad)}; allowed: {', '.join(allowed)}")
        gt = _np(t["gt_class"]).astype(np.int64)
        if gt.min() < 0 or gt.max() >= K:
            raise f(path, f"gt_class outside [0, {K}) (found [{gt.min()}, {gt.max()}]): built with other anchors?")
        fut = _np(pc.list_flatten(t["future"]))
        if not np.isfinite(fut).all():
            raise f(path, f"future holds NaN/inf in {int((~np.isfinite(fut.reshape(n, -1))).any(1).sum())} row(s)")
        self._rasters(t, size_px)
        order = np.argsort(idx)  # tokens/splits indexed by sample_idx
        tokens = t["token"].combine_chunks().take(pa.array(order))
        splits = t["split"].combine_chunks().take(pa.array(order))
        self._counts_samples(t)
        return n, tokens, splits

    def _rasters(self, t: pa.Table, size_px: int) -> None:
        f, sp = self.fail, self.root / SAMPLES_NAME
        files = _np(t["raster_file"])
        rows = _np(t["raster_row"]).astype(np.int64)
        names, inv = np.unique(files, return_inverse=True)
        max_row = np.full(len(names), -1, dtype=np.int64)
        np.maximum.at(max_row, inv, rows)
        if rows.min() < 0:
            raise f(sp, f"negative raster_row {int(rows.min())}")
        self._shard_rows: dict[str, int] = {}
        for name, top in zip(names.tolist(), max_row.tolist(), strict=True):
            if not name or "/" in name or "\\" in name or name.startswith("."):
                raise f(sp, f"raster_file {name!r} is not a file name under {RASTERS_DIR}/")
            path = self.root / RASTERS_DIR / name
            if not path.is_file():
                raise f(path, "raster shard is missing (samples.parquet refers to it)")
            try:
                shape, dtype, offset = npy_header(path)
            except (ValueError, OSError, SyntaxError) as e:
                raise f(path, f"raster shard is not a readable .npy file ({e})") from None
            want_shape = (size_px, size_px, RASTER_CHANNELS)
            if dtype != np.uint8 or len(shape) != 4 or shape[1:] != want_shape:
                raise f(path, f"raster shard is {dtype} {list(shape)}, expected uint8 [n, {size_px}, {size_px}, 3] "
                              f"(manifest.json raster.size_px = {size_px})")
            want = offset + int(np.prod(shape))
            have = path.stat().st_size
            if have != want:
                raise f(path, f"raster shard is {have} bytes but its header ({shape[0]} rows of {size_px}x{size_px}x3) "
                              f"needs {want}: the file is truncated{' ' if have < want else ' or padded '}"
                              f"({'a build or copy that did not finish' if have < want else 'extra bytes'})")
            if top >= shape[0]:
                raise f(sp, f"raster_row {top} is beyond shard {name} ({shape[0]} rows)")
            self._shard_rows[name] = shape[0]

    def _counts_samples(self, t: pa.Table) -> None:
        want = self.m.get("counts", {}).get("samples")
        if not isinstance(want, dict):
            return
        vc = {d["values"]: d["counts"] for d in pc.value_counts(t["role"]).to_pylist()}
        bad = [f"{r}: {vc.get(r, 0)} rows vs {want[r]}" for r in ROLES if r in want and want[r] != vc.get(r, 0)]
        if bad:
            raise self.fail(self.root / SAMPLES_NAME, f"row counts per role disagree with manifest.json counts.samples "
                                                      f"({'; '.join(bad)})")

    # --- labels -----------------------------------------------------------------------------
    def _labels(self, K: int, rule_ids: list[str], n: int, tokens: pa.Array, splits: pa.Array) -> dict[str, int]:
        f, ldir = self.fail, self.root / LABELS_DIR
        if not rule_ids:
            return {}
        if not ldir.is_dir():
            raise f(ldir, f"is missing (manifest.json lists the rules {rule_ids})")
        seen: dict[str, list[np.ndarray]] = {r: [] for r in rule_ids}
        for path in sorted(ldir.rglob("*.parquet")):
            rel = path.relative_to(ldir).parts
            if len(rel) != 3 or not rel[0].startswith("split=") or not rel[1].startswith("rule="):
                raise f(path, f"is not at {LABELS_DIR}/split=<split>/rule=<rule_id>/<part>.parquet")
            split, rule = rel[0][len("split="):], rel[1][len("rule="):]
            if rule not in seen:
                raise f(path, f"holds labels of rule {rule!r}, which manifest.json does not list ({', '.join(rule_ids)})")
            _check_schema(f, path, _schema(f, path), LABEL_TYPES, forbidden=LABEL_PARTITIONS)
            t = _read(f, path, list(LABEL_TYPES))
            if t.num_rows == 0:
                continue
            _no_nulls(f, path, t)
            comp = t["compliant"].combine_chunks()
            lens = _np(pc.list_value_length(comp))
            if (lens != K).any():
                raise f(path, f"compliant has length(s) {_short(sorted(set(lens.tolist())))}, expected K = {K} "
                              f"(anchors.npy): labelled with other anchors")
            flat = _np(pc.list_flatten(comp)).astype(bool).reshape(-1, K)
            ncomp = _np(t["n_compliant"]).astype(np.int64)
            sums = flat.sum(1)
            if (ncomp != sums).any():
                i = int(np.flatnonzero(ncomp != sums)[0])
                raise f(path, f"n_compliant disagrees with compliant in {int((ncomp != sums).sum())} row(s) "
                              f"(first: row {i}, {ncomp[i]} vs {sums[i]})")
            inactive = ~_np(t["active"]).astype(bool)
            if (inactive & (sums != K)).any():
                raise f(path, f"{int((inactive & (sums != K)).sum())} inactive row(s) are not all-compliant "
                              f"(an inactive rule is all-True)")
            sidx = _np(t["sample_idx"]).astype(np.int64)
            if sidx.min() < 0 or sidx.max() >= n:
                raise f(path, f"sample_idx outside 0..{n - 1} (found [{sidx.min()}, {sidx.max()}]): not a sample of "
                              f"samples.parquet")
            ix = pa.array(sidx)
            wrong_split = pc.invert(pc.equal(splits.take(ix), split))
            if pc.any(wrong_split).as_py():
                bad = sidx[_np(wrong_split).astype(bool)]
                raise f(path, f"sample_idx {_short(bad.tolist())} belong to another split than {split!r}")
            wrong_tok = pc.invert(pc.equal(tokens.take(ix), t["token"].combine_chunks()))
            if pc.any(wrong_tok).as_py():
                bad = sidx[_np(wrong_tok).astype(bool)]
                raise f(path, f"token disagrees with samples.parquet for sample_idx {_short(bad.tolist())}")
            seen[rule].append(sidx)
        rows: dict[str, int] = {}
        for rule, parts in seen.items():
            all_idx = np.concatenate(parts) if parts else np.zeros(0, np.int64)
            c = np.bincount(all_idx, minlength=n)
            if (c > 1).any():
                dup = np.flatnonzero(c > 1)
                raise f(ldir / f"split=*/rule={rule}", f"duplicate label rows for sample_idx {_short(dup.tolist())} "
                                                       f"(at most one row per sample and rule)")
            rows[rule] = int(len(all_idx))
        want = self.m.get("counts", {}).get("label_rows")
        if isinstance(want, dict):
            bad = [f"{r}: {rows.get(r, 0)} rows vs {v}" for r, v in want.items() if r in rows and rows[r] != v]
            if bad:
                raise f(ldir, f"label row counts disagree with manifest.json counts.label_rows ({'; '.join(bad)})")
        return rows

    # --- failures.parquet -------------------------------------------------------------------
    def _failures(self) -> None:
        path = self.root / FAILURES_NAME
        if path.exists():
            _check_schema(self.fail, path, _schema(self.fail, path), FAILURE_TYPES)
