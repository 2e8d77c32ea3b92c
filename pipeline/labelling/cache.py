"""The build's content-addressed cache under ``<out>/cache/`` and the output directory's lock.

    <out>/cache/base-<base_key>/            everything that depends only on the *base*
        base.json, samples.parquet, anchors.npy/.json, sample_failures.parquet
        rasters/<split>-<shard>.npy (+ .done.json marker with the shard's failures)
        labels/rule=<id>/sha=<rule sha256[:16]>/split=<split>/part-<shard>.parquet (+ .done.json)

Every file here is written through :mod:`pipeline.atomic` (a hidden temp name, then
``os.replace``). A part counts as done when its ``.done.json`` marker (written after the part)
exists and the part reads back with the marker's row count; a corrupt part is a BuildError
naming the file. Part names are deterministic per chunk, so a re-run never duplicates rows.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.labelling.manifest import (
    BuildError,
    atomic_target,
    atomic_write_json,
    format_exception,
    is_write_error,
)
from pipeline.labelling.samples import Failure
from pipeline.labelling.schema import raster_file_name

# ----------------------------------------------------------------------------- layout


def base_dir_of(out: Path, base_key: str) -> Path:
    """The cache directory of one base (see :func:`pipeline.labelling.plan.base_key`)."""
    return out / "cache" / f"base-{base_key}"


def rule_cache_dir(base_dir: Path, rule_id: str, sha: str, split: str) -> Path:
    return Path(base_dir) / "labels" / f"rule={rule_id}" / f"sha={sha[:16]}" / f"split={split}"


def label_part(base_dir: Path, rule_id: str, sha: str, split: str, shard: int) -> Path:
    return rule_cache_dir(base_dir, rule_id, sha, split) / f"part-{shard:05d}.parquet"


def raster_part(base_dir: Path, split: str, shard: int) -> Path:
    return Path(base_dir) / "rasters" / raster_file_name(split, shard)


def marker_of(part: Path) -> Path:
    return part.with_name(part.name.rsplit(".", 1)[0] + ".done.json")


# ----------------------------------------------------------------------------- markers


def part_done(part: Path, expect_rows: int | None = None) -> bool:
    """True when the part and its marker exist and agree; raises BuildError on a corrupt part."""
    marker = marker_of(part)
    if not (marker.exists() and part.exists()):
        return False
    try:
        meta = json.loads(marker.read_text())
    except json.JSONDecodeError:
        return False  # a marker is written atomically; an unreadable one is treated as absent
    try:
        if part.suffix == ".parquet":
            rows = pq.read_metadata(part).num_rows
        else:
            rows = int(np.load(part, mmap_mode="r").shape[0])
    except Exception as exc:
        raise BuildError(
            f"corrupt cached part {part} ({type(exc).__name__}: {exc}); delete it and its "
            f"{marker.name} and re-run the build to recompute that chunk"
        ) from None
    if rows != meta.get("rows") or (expect_rows is not None and rows != expect_rows and part.suffix == ".npy"):
        raise BuildError(
            f"cached part {part} has {rows} rows but its marker says {meta.get('rows')}; delete both and re-run"
        )
    return True


def marker_rows(part: Path) -> int:
    """The row count recorded in a part's marker."""
    return json.loads(marker_of(part).read_text())["rows"]


def marker_failures(part: Path) -> list[Failure]:
    meta = json.loads(marker_of(part).read_text())
    return [Failure(**f) for f in meta.get("failures", [])]


# ----------------------------------------------------------------------------- writers


def write_parquet_atomic(table: pa.Table, path: Path) -> None:
    with atomic_target(path) as tmp:
        pq.write_table(table, tmp)


def write_npy_atomic(arr: np.ndarray, path: Path) -> None:
    with atomic_target(path) as tmp, open(tmp, "wb") as fh:  # a short write is a full disk (atomic)
        np.save(fh, arr)


def write_marker(part: Path, rows: int, failures: list[Failure], extra: dict | None = None) -> None:
    atomic_write_json(marker_of(part), {"rows": rows, "failures": [f.__dict__ for f in failures], **(extra or {})})


def link(src: Path, dst: Path) -> None:
    """Hard-link a cache file into a dataset directory (copy where links fail)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


# ----------------------------------------------------------------------------- corrupt cache


def datasets_of(out: Path, base_dir: Path) -> list[Path]:
    """The published ``ds-*`` directories whose files are hard links into ``base_dir``."""
    found = []
    rel = str(base_dir.relative_to(out))
    for d in sorted(out.glob("ds-*")):
        try:
            m = json.loads((d / "manifest.json").read_text())
            linked = m["config"]["base_cache"] == rel
        except Exception:  # unreadable manifest: it may be linked, name it too
            linked = d.is_dir()
        if linked:
            found.append(d)
    return found


@contextlib.contextmanager
def cache_file(out: Path, base_dir: Path, *paths: Path):
    """Turn a corrupt (truncated, garbled) file of an earlier build's cache into one BuildError.

    The published dataset files are hard links to the cache copies, so the fix names both."""
    try:
        yield
    except BuildError:
        raise
    except OSError as exc:
        if is_write_error(exc):
            raise
        raise _corrupt(out, base_dir, paths, exc) from None
    except Exception as exc:  # JSONDecodeError, ArrowInvalid, numpy's EOF ValueError, a missing key
        raise _corrupt(out, base_dir, paths, exc) from None


def _corrupt(out: Path, base_dir: Path, paths: tuple[Path, ...], exc: BaseException) -> BuildError:
    names = " or ".join(str(p) for p in paths)
    dirs = [str(base_dir)] + [str(d) for d in datasets_of(out, base_dir)]
    what = dirs[0] if len(dirs) == 1 else ", ".join(dirs[:-1]) + " and " + dirs[-1]
    return BuildError(
        f"{names} of an earlier build is unreadable ({format_exception(exc)}); delete {what} "
        f"and re-run the same command (it is rebuilt)"
    )


# ----------------------------------------------------------------------------- the lock


@contextlib.contextmanager
def build_lock(out: Path):
    """One build per output directory at a time: an exclusive ``flock`` on OUT/.build.lock,
    released by the kernel when the holder exits (a killed build leaves no stale lock)."""
    import fcntl

    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise BuildError(f"--out {out} exists and is not a directory; pass a directory") from None
    except OSError as exc:
        raise BuildError(f"cannot create --out {out}: {exc.strerror}; pass a writable directory") from None
    if not out.is_dir():
        raise BuildError(f"--out {out} exists and is not a directory; pass a directory")
    try:
        fh = open(out / ".build.lock", "a+")  # noqa: SIM115 - held for the whole build
    except OSError as exc:
        raise BuildError(f"cannot write in --out {out} ({exc.strerror}); pass a writable directory") from None
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.seek(0)
        holder = fh.read().strip() or "?"
        fh.close()
        raise BuildError(f"another build is running on --out {out} (pid {holder}); wait for it to finish "
                         "or use another --out") from None
    try:
        fh.seek(0)
        fh.truncate()
        fh.write(str(os.getpid()))
        fh.flush()
        yield
    finally:
        # A build that wrote nothing (bad input found late) leaves nothing behind.
        if [p.name for p in out.iterdir()] == [".build.lock"]:
            (out / ".build.lock").unlink(missing_ok=True)
            if created:
                with contextlib.suppress(OSError):
                    out.rmdir()
        fh.close()
