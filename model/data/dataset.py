"""A torch dataset over one ``shift-label build`` directory (ARTIFACTS.md), yielding :class:`Batch`.

    from model.data import ArtifactDataset, make_loader
    ds = ArtifactDataset("data/artifacts/ds-1234abcd", role="train", rules="unified")
    loader = make_loader(ds, batch_size=16, shuffle=True, num_workers=2, seed=0)
    for batch in loader:            # model.api.Batch
        ...
    ds.anchors                      # [K, 12, 2] float32 tensor

What is read, and how:
* ``manifest.json`` first: missing -> the build is incomplete (it is written last); another
  ``schema_version`` -> :class:`ArtifactSchemaError` naming both versions and the fix.
* then the whole directory is checked against the contract by ``model.data.validate`` (schema,
  uniqueness, list lengths, K, raster shard headers and sizes; once per process): a breach is
  :class:`ArtifactInvalid`, one line naming the file, the problem and the fix.
* ``samples.parquet`` with pyarrow (only the needed columns), filtered by ``role``, ``city``
  (a city ``boston``/``singapore`` or a map location name) and a seeded ``fraction`` subset.
* rule labels with ``pyarrow.dataset`` over the hive partitions ``split=/rule=``, filtered by
  split and rule before reading, and densified once into ``[N, R, K]`` bool (vectorised).
  A (sample, rule) without a label row (its rule raised during labelling) has *no* label:
  ``labelled`` / ``Batch.rule_mask`` is False there and losses must mask it (the placeholder in
  ``rule_labels`` is all-True). ``missing_labels``: ``"mask"`` (default), ``"drop"`` (the sample
  is left out) or ``"error"``. A selected rule with no label at all among the selected samples is
  an :class:`ArtifactError` naming it (it would otherwise look all-compliant).
* rasters with ``np.load(mmap_mode="r")``, opened lazily in each worker process; a batch is
  gathered with one fancy index per raster shard (``__getitems__``), never per sample.

Images are ``uint8 / 255`` in ``[0, 1]`` (the reference feeds 0..255; see ``model.api.Batch``).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as pads
import pyarrow.parquet as pq
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from model.api import Batch
from model.data.errors import FIX as _FIX
from model.data.errors import ArtifactError, ArtifactInvalid, ArtifactSchemaError
from model.data.schema import (
    ANCHORS_NAME,
    ARTIFACT_SCHEMA_VERSION,
    FAILURES_NAME,
    FUTURE_STEPS,
    LABELS_DIR,
    MANIFEST_NAME,
    PAPER_RULE_SETS,
    RASTERS_DIR,
    REQUIRED_SAMPLE_COLUMNS,
    ROLES,
    SAMPLES_NAME,
    STATE_COLUMNS,
    UNIFIED,
    anchors_sha256,
)
from model.data.validate import validate_artifacts

__all__ = ["ArtifactDataset", "ArtifactError", "ArtifactInvalid", "ArtifactSchemaError", "make_loader", "read_manifest",
           "resolve_rules", "sample_columns"]


def sample_columns(root: str | Path, sample_idx: np.ndarray, names: Sequence[str]) -> dict[str, np.ndarray]:
    """Those of the columns ``names`` that ``root/samples.parquet`` has (optional ones, e.g.
    ``scene_name``, ``state_nan_mask``), each [N] for the rows ``sample_idx`` in that order: one
    read of just those columns; a column the file lacks is left out."""
    path = Path(root) / SAMPLES_NAME
    present = [n for n in names if n in pq.read_schema(path).names]
    t = pq.read_table(path, columns=["sample_idx", *present])
    idx = t["sample_idx"].to_numpy().astype(np.int64)
    row_of = np.full(int(idx.max()) + 1, -1, dtype=np.int64)
    row_of[idx] = np.arange(len(idx))
    rows = row_of[np.asarray(sample_idx, dtype=np.int64)]
    return {n: t[n].to_numpy(zero_copy_only=False)[rows] for n in present}


def read_manifest(root: str | Path) -> dict[str, Any]:
    """Load and check ``<root>/manifest.json`` (presence, JSON, schema version)."""
    root = Path(root)
    path = root / MANIFEST_NAME
    if not root.is_dir():
        raise ArtifactError(f"artifact directory {root} does not exist: pass the dataset directory "
                            f"(<out>/ds-...) that `shift-label build` printed")
    if not path.is_file():
        found = sorted(p.parent.name for p in root.glob(f"ds-*/{MANIFEST_NAME}"))
        hint = f" (did you mean one of: {', '.join(found)}?)" if found else ""
        raise ArtifactError(f"no {MANIFEST_NAME} in {root}{hint}: the manifest is written last, so this build is "
                            f"missing or incomplete; {_FIX} (it resumes)")
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise ArtifactError(f"{path} is not valid JSON ({e}); {_FIX}") from None
    except UnicodeDecodeError as e:
        raise ArtifactError(f"{path} is not UTF-8 text (byte {e.start}: {e.reason}); {_FIX}") from None
    if not isinstance(manifest, dict):
        raise ArtifactError(f"{path} holds a JSON {type(manifest).__name__}, not an object; {_FIX}")
    version = manifest.get("schema_version")
    if version != ARTIFACT_SCHEMA_VERSION:
        raise ArtifactSchemaError(
            f"{path} has artifact schema_version {version!r}, but this model package reads version "
            f"{ARTIFACT_SCHEMA_VERSION}: {_FIX} with this toolkit version (or install the shift-toolkit "
            f"release that wrote it)")
    return manifest


def resolve_rules(spec: str | Sequence[str] | None, manifest: dict[str, Any]) -> list[str]:
    """Rule ids for ``spec``: None -> []; a rule-set name ("unified" = every rule in the build,
    or a set of the manifest's ``rule_sets``, e.g. "stop", "drivability") or rule id; or a list of
    those. The sets are the build's (never a hard-coded copy): a paper set the build lacks is
    refused naming the sets it has."""
    if spec is None:
        return []
    available = [r["id"] for r in manifest.get("rules", [])]
    sets: dict[str, list[str]] = {k: list(v) for k, v in manifest.get("rule_sets", {}).items()}
    sets[UNIFIED] = list(available)
    items = [spec] if isinstance(spec, str) else list(spec)
    out: list[str] = []
    for item in items:
        if item in PAPER_RULE_SETS and item not in sets and item not in available:
            raise ArtifactError(f"rule set {item!r} (one of the paper's rule sets) is not in this build: its "
                                f"manifest.json rule_sets are {', '.join(k for k in sets if k != UNIFIED) or 'none'}; "
                                "rebuild the labels with the rules of that set (`shift-label build`)")
        ids = sets.get(item, [item])
        for rid in ids:
            if rid not in available:
                raise ArtifactError(f"rule {rid!r} (from {item!r}) is not in this build; available rules: "
                                    f"{', '.join(available) or 'none'}; rule sets: {', '.join(sorted(sets))}")
            if rid not in out:
                out.append(rid)
    return out


def _read_parquet(path: Path, columns: Sequence[str] | None = None) -> pa.Table:
    if not path.is_file():
        raise ArtifactError(f"{path} is missing; {_FIX}")
    try:
        schema = pq.read_schema(path)
        if columns is not None:
            missing = [c for c in columns if c not in schema.names]
            if missing:
                raise ArtifactError(f"{path} lacks columns {missing} of schema {ARTIFACT_SCHEMA_VERSION}; {_FIX}")
        return pq.read_table(path, columns=list(columns) if columns is not None else None)
    except (pa.ArrowInvalid, OSError) as e:
        raise ArtifactError(f"{path} is not a readable Parquet file ({e}); {_FIX}") from None


def _identity(x):
    return x


class ArtifactDataset(Dataset):
    """Samples of one role of an artifact directory. See the module docstring.

    Args:
        root: the dataset directory (holding ``manifest.json``).
        role: ``"train"``, ``"val"`` or ``"test"``.
        rules: rule ids / rule-set names whose labels go into ``Batch.rule_labels`` (order kept
            in ``rule_names``); None for none (R = 0).
        city: keep only ``boston``/``singapore`` (or one map location); None keeps all.
        fraction: seeded random subset of this share of the samples (low-data runs).
        seed: seed of that subset.
        missing_labels: ``"mask"`` | ``"drop"`` | ``"error"`` (see the module docstring).
    """

    def __init__(
        self,
        root: str | Path,
        role: str = "train",
        rules: str | Sequence[str] | None = None,
        city: str | None = None,
        fraction: float = 1.0,
        seed: int = 0,
        missing_labels: str = "mask",
    ):
        if role not in ROLES:
            raise ValueError(f"role must be one of {ROLES}, got {role!r}")
        if not 0.0 < fraction <= 1.0:
            raise ValueError(f"fraction must be in (0, 1], got {fraction}")
        if missing_labels not in ("mask", "drop", "error"):
            raise ValueError(f"missing_labels must be 'mask', 'drop' or 'error', got {missing_labels!r}")
        self.root = Path(root)
        self.manifest = read_manifest(self.root)
        validate_artifacts(self.root, self.manifest)  # the whole contract, once per process and directory
        self.role, self.city, self.fraction, self.seed = role, city, float(fraction), int(seed)
        self.rule_names = resolve_rules(rules, self.manifest)

        self.anchors = self._read_anchors()
        self.num_classes = int(self.anchors.shape[0])

        table = _read_parquet(self.root / SAMPLES_NAME, REQUIRED_SAMPLE_COLUMNS)
        mask = pc.equal(table["role"], role)
        if city is not None:
            mask = pc.and_(mask, pc.or_(pc.equal(table["city"], city), pc.equal(table["location"], city)))
        table = table.filter(mask)
        if table.num_rows == 0:
            raise ArtifactError(f"no {role!r} samples{f' in {city!r}' if city else ''} in {self.root / SAMPLES_NAME}")
        order = np.argsort(table["sample_idx"].to_numpy(), kind="stable")
        table = table.take(pa.array(order))
        if fraction < 1.0:
            n = max(1, int(round(fraction * table.num_rows)))
            keep = np.sort(np.random.default_rng(seed).choice(table.num_rows, size=n, replace=False))
            table = table.take(pa.array(keep))

        labels, have = self._read_labels(table)
        self._check_rules_labelled(table, have)
        if self.rule_names and not have.all():
            if missing_labels == "error":
                bad = table["sample_idx"].to_numpy()[~have.all(1)][:5]
                raise ArtifactError(f"samples {bad.tolist()} have no label for some of {self.rule_names} "
                                    f"(their rule raised; see failures.parquet)")
            if missing_labels == "drop":
                keep_rows = np.flatnonzero(have.all(1))
                table, labels, have = table.take(pa.array(keep_rows)), labels[keep_rows], have[keep_rows]
        self.samples = table
        self.rule_labels, self.rule_mask = labels, have
        self._load_columns(table)
        self._mmaps: dict[int, np.ndarray] = {}

    @property
    def labelled(self) -> np.ndarray:
        """``[N, R]`` bool: True where sample i has a label row for rule j (``Batch.rule_mask``).
        Where it is False the label is unknown (the rule raised during labelling), not compliant:
        ``rule_labels`` is all-True there only as a placeholder, and losses must mask it."""
        return self.rule_mask

    def label_coverage(self) -> dict[str, float]:
        """Share of this dataset's samples labelled, per selected rule."""
        n = max(len(self.rule_mask), 1)
        return {r: float(self.rule_mask[:, j].sum()) / n for j, r in enumerate(self.rule_names)}

    # --- reading ---------------------------------------------------------------------------
    def _check_rules_labelled(self, table: pa.Table, have: np.ndarray) -> None:
        """A selected rule without a single label among these samples would be all-True (all
        compliant) everywhere: refuse it, naming the rule and the fix."""
        empty = [r for j, r in enumerate(self.rule_names) if not have[:, j].any()]
        if not empty:
            return
        where = f"{table.num_rows} {self.role!r} samples" + (f" in {self.city!r}" if self.city else "")
        fails = ""
        fpath = self.root / FAILURES_NAME
        if fpath.is_file():
            try:
                ft = pq.read_table(fpath, columns=["rule"])
                n_f = int(pc.sum(pc.is_in(ft["rule"], pa.array(empty))).as_py() or 0)
                fails = f"; {fpath} lists {n_f} failure(s) of {'it' if len(empty) == 1 else 'them'}"
            except (pa.ArrowException, OSError, KeyError):
                pass
        raise ArtifactError(
            f"rule(s) {empty} have no label for any of the {where} of {self.root} (the rule raised on every "
            f"sample during labelling{fails}): fix the rule and re-run `shift-label build`, or leave it out of the "
            f"rules trained on (e.g. --set stage1.rule_sets=... without the set that holds it)")

    def _read_anchors(self) -> torch.Tensor:
        path = self.root / ANCHORS_NAME
        if not path.is_file():
            raise ArtifactError(f"{path} is missing; {_FIX}")
        try:
            arr = np.load(path)
        except (ValueError, OSError) as e:
            raise ArtifactError(f"{path} is not a readable .npy file ({e}); {_FIX}") from None
        if arr.ndim != 3 or arr.shape[1:] != (FUTURE_STEPS, 2):
            raise ArtifactError(f"{path} has shape {arr.shape}, expected [K, {FUTURE_STEPS}, 2]; {_FIX}")
        want = self.manifest.get("anchors", {}).get("sha256")
        if want:
            # the pipeline hashes the float32 C-order array bytes; the file bytes are accepted too
            have = {anchors_sha256(arr), hashlib.sha256(path.read_bytes()).hexdigest()}
            if want not in have:
                raise ArtifactError(f"{path} does not match the sha256 in {MANIFEST_NAME}: the anchors were "
                                    f"replaced after the build; {_FIX}")
        return torch.from_numpy(np.ascontiguousarray(arr, dtype=np.float32))

    def _read_labels(self, table: pa.Table) -> tuple[np.ndarray, np.ndarray]:
        n, r, k = table.num_rows, len(self.rule_names), self.num_classes
        labels = np.ones((n, r, k), dtype=bool)
        have = np.zeros((n, r), dtype=bool)
        if r == 0:
            return labels, have
        ldir = self.root / LABELS_DIR
        if not ldir.is_dir():
            raise ArtifactError(f"{ldir} is missing; {_FIX}")
        idx = table["sample_idx"].to_numpy().astype(np.int64)
        pos = np.full(int(idx.max()) + 1, -1, dtype=np.int64)
        pos[idx] = np.arange(n)
        splits = sorted(set(table["split"].to_pylist()))
        part = pads.partitioning(pa.schema([("split", pa.string()), ("rule", pa.string())]), flavor="hive")
        try:
            dset = pads.dataset(ldir, format="parquet", partitioning=part)
            filt = pc.field("split").isin(splits) & pc.field("rule").isin(self.rule_names)
            lt = dset.to_table(columns=["sample_idx", "rule", "compliant"], filter=filt)
        except (pa.ArrowInvalid, OSError) as e:
            raise ArtifactError(f"rule labels under {ldir} cannot be read ({e}); {_FIX}") from None
        sidx = lt["sample_idx"].to_numpy().astype(np.int64)
        lens = pc.list_value_length(lt["compliant"]).to_numpy(zero_copy_only=False)
        if len(lens) and (lens != k).any():
            raise ArtifactError(f"label rows under {ldir} have {sorted(set(lens.tolist()))} anchors, anchors.npy has {k}; {_FIX}")
        flat = pc.list_flatten(lt["compliant"]).to_numpy(zero_copy_only=False).astype(bool).reshape(-1, k)
        rule_col = lt["rule"].to_numpy(zero_copy_only=False)
        in_range = sidx < len(pos)
        row = np.where(in_range, pos[np.minimum(sidx, len(pos) - 1)], -1)
        for j, rid in enumerate(self.rule_names):
            sel = (rule_col == rid) & (row >= 0)
            rows = row[sel]
            if len(np.unique(rows)) != len(rows):
                raise ArtifactError(f"duplicate label rows for rule {rid!r} under {ldir}; {_FIX}")
            labels[rows, j] = flat[sel]
            have[rows, j] = True
        return labels, have

    def _load_columns(self, table: pa.Table) -> None:
        self.sample_idx = table["sample_idx"].to_numpy().astype(np.int64)
        self.state = np.nan_to_num(np.stack([table[c].to_numpy(zero_copy_only=False) for c in STATE_COLUMNS], 1)
                                   .astype(np.float32))
        fut = pc.list_flatten(table["future"]).to_numpy(zero_copy_only=False).astype(np.float32)
        self.future = fut.reshape(table.num_rows, FUTURE_STEPS, 2)
        self.gt_class = table["gt_class"].to_numpy().astype(np.int64)
        if self.gt_class.min() < 0 or self.gt_class.max() >= self.num_classes:
            raise ArtifactError(f"gt_class outside [0, {self.num_classes}) in {self.root / SAMPLES_NAME}; {_FIX}")
        self.city_is_boston = pc.equal(table["city"], "boston").to_numpy(zero_copy_only=False).astype(bool)
        files = table["raster_file"].to_numpy(zero_copy_only=False)
        self.raster_files, self.raster_file_id = np.unique(files, return_inverse=True)
        self.raster_row = table["raster_row"].to_numpy().astype(np.int64)
        for f in self.raster_files:
            if not (self.root / RASTERS_DIR / f).is_file():
                raise ArtifactError(f"raster shard {self.root / RASTERS_DIR / f} is missing; {_FIX}")

    def _raster(self, file_id: int) -> np.ndarray:
        arr = self._mmaps.get(file_id)
        if arr is None:
            path = self.root / RASTERS_DIR / self.raster_files[file_id]
            try:
                arr = np.load(path, mmap_mode="r")
            except (ValueError, OSError) as e:
                raise ArtifactError(f"raster shard {path} is not a readable .npy file ({e}); {_FIX}") from None
            if arr.ndim != 4 or arr.shape[-1] != 3 or arr.dtype != np.uint8:
                raise ArtifactError(f"raster shard {path} is {arr.dtype} {arr.shape}, expected uint8 [n, H, W, 3]; {_FIX}")
            self._mmaps[file_id] = arr
        return arr

    # --- torch Dataset protocol ------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.sample_idx)

    def __getitems__(self, indices: Sequence[int]) -> Batch:
        """A whole batch at once: one fancy index per raster shard."""
        ix = np.asarray(indices, dtype=np.int64)
        fid = self.raster_file_id[ix]
        rows = self.raster_row[ix]
        first = self._raster(int(fid[0]))
        images = np.empty((len(ix), *first.shape[1:]), dtype=np.uint8)
        for f in np.unique(fid):
            sel = np.flatnonzero(fid == f)
            shard = self._raster(int(f))
            r = rows[sel]
            if r.max() >= shard.shape[0]:
                raise ArtifactError(f"raster_row {int(r.max())} beyond shard {self.raster_files[f]} ({shard.shape[0]} rows); {_FIX}")
            images[sel] = shard[r]
        image = torch.from_numpy(images).permute(0, 3, 1, 2).float().div_(255.0).contiguous()
        return Batch(
            image=image,
            state=torch.from_numpy(self.state[ix]),
            future=torch.from_numpy(self.future[ix]),
            gt_class=torch.from_numpy(self.gt_class[ix]),
            rule_labels=torch.from_numpy(self.rule_labels[ix]),
            sample_idx=torch.from_numpy(self.sample_idx[ix]),
            city_is_boston=torch.from_numpy(self.city_is_boston[ix]),
            rule_mask=torch.from_numpy(self.rule_mask[ix]),
        )

    def __getitem__(self, i: int) -> Batch:
        return self.__getitems__([i])

    def batch(self, rows: Sequence[int] | np.ndarray) -> Batch:
        """The :class:`model.api.Batch` of these rows (positions 0..len-1 of this dataset, not
        ``sample_idx``; ``position_of`` maps one to the other). Rows must be integers in range
        (no negative indexing, no floats or booleans): anything else is a ValueError."""
        ix = np.asarray(rows).reshape(-1)
        if ix.size == 0:
            raise ValueError("no rows given: pass at least one row of the dataset")
        if ix.dtype.kind not in "iu":
            raise ValueError(f"rows must be integers (positions 0..{len(self) - 1}), got {ix.dtype}")
        if ix.min() < 0 or ix.max() >= len(self):
            raise ValueError(f"rows must be in 0..{len(self) - 1} (the {self.role} role has {len(self)} samples), "
                             f"got {int(ix.min())}..{int(ix.max())}")
        return self.__getitems__(ix.astype(np.int64))

    def position_of(self, sample_idx: Sequence[int] | np.ndarray) -> np.ndarray:
        """Rows of this dataset holding these ``sample_idx``; a KeyError names any it lacks."""
        want = np.asarray(sample_idx, dtype=np.int64).reshape(-1)
        order = np.argsort(self.sample_idx, kind="stable")
        pos = np.searchsorted(self.sample_idx[order], want)
        pos = np.clip(pos, 0, max(len(order) - 1, 0))
        found = len(order) > 0 and self.sample_idx[order][pos] == want
        if not np.all(found):
            missing = want[~np.asarray(found, dtype=bool)] if len(order) else want
            raise KeyError(f"sample_idx {missing[:5].tolist()} not in the {self.role} role of {self.root}")
        return order[pos]

    def __getstate__(self) -> dict[str, Any]:  # worker processes open their own memory maps
        state = self.__dict__.copy()
        state["_mmaps"] = {}
        return state

    # --- identity --------------------------------------------------------------------------
    @property
    def data_hash(self) -> str:
        """sha256 over what selects these samples and labels (dataset id, role, rules, filters,
        the selected sample indices)."""
        h = hashlib.sha256()
        h.update(json.dumps({"dataset_id": self.manifest.get("dataset_id"), "role": self.role, "rules": self.rule_names,
                             "city": self.city, "fraction": self.fraction, "seed": self.seed}, sort_keys=True).encode())
        h.update(self.sample_idx.tobytes())
        return h.hexdigest()


def make_loader(
    dataset: ArtifactDataset,
    batch_size: int,
    shuffle: bool = False,
    num_workers: int = 0,
    seed: int | None = 0,
    drop_last: bool = False,
    pin_memory: bool = False,
    *,
    sampler: Sampler | None = None,
    persistent_workers: bool | None = None,
) -> DataLoader:
    """A DataLoader yielding :class:`Batch` (batched reads), the one loader of this package (the
    trainer's and the evaluation's loaders are made here, ``model.training.context``).

    ``seed``: the loader's own generator (the shuffle order and the workers' base seed depend
    only on it); ``None``: none of its own, so every pass draws its base seed from torch's global
    generator (the trainer's loaders: their order comes from ``sampler``, a seeded
    ``DistributedSampler``). ``persistent_workers``: default ``num_workers > 0``."""
    return DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=shuffle,
        sampler=sampler,
        num_workers=num_workers,
        collate_fn=_identity,
        generator=None if seed is None else torch.Generator().manual_seed(seed),
        drop_last=drop_last,
        pin_memory=pin_memory,
        persistent_workers=num_workers > 0 if persistent_workers is None else persistent_workers,
    )
