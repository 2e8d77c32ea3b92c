"""Content hashes, dataset ids, atomic writes and the build manifest."""

from __future__ import annotations

import errno
import hashlib
import json
import platform
import shutil
import traceback
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path

from pipeline.atomic import atomic_target, atomic_write_bytes, atomic_write_json, tmp_path_for  # noqa: F401 (re-exported)
from pipeline.hashing import file_sha256
from pipeline.labelling.schema import ARTIFACT_SCHEMA_VERSION


class BuildError(RuntimeError):
    """A build input or state problem; the message names the problem and the fix."""


def format_exception(exc: BaseException) -> str:
    """``exc`` as the one line (type: message) that error messages quote."""
    return "".join(traceback.format_exception_only(type(exc), exc)).strip()


_NO_SPACE = (errno.ENOSPC, errno.EDQUOT)
WRITE_ERRNOS = {errno.ENOSPC: "no space left on device", errno.EDQUOT: "disk quota exceeded",
                errno.EROFS: "read-only file system", errno.EACCES: "permission denied",
                errno.EPERM: "permission denied"}


def is_write_error(exc: BaseException) -> bool:
    """True for an OS error the user fixes on the output side (disk full, read-only, permissions)."""
    return isinstance(exc, OSError) and exc.errno in WRITE_ERRNOS


def write_failed(exc: OSError, out: Path) -> BuildError:
    """One line for a write that failed under ``out``: the file, the reason, the free space, the fix."""
    where = exc.filename or out
    try:
        free = f"{shutil.disk_usage(out).free / 2**20:.0f} MiB free on the disk of {out}"
    except OSError:
        free = f"the disk of {out}"
    fix = ("free some space" if exc.errno in _NO_SPACE
           else "fix the permissions (or pass another --out)")
    return BuildError(f"could not write {where} ({WRITE_ERRNOS.get(exc.errno, exc.strerror)}; {free}): "
                      f"{fix}, then re-run the same command: finished chunks are kept in {out}/cache/ and "
                      "reused, no dataset was published")


def read_dataset_manifest(ds_dir: Path, fix: str) -> dict:
    """The ``manifest.json`` of a published dataset directory, checked before anyone indexes into
    it: readable UTF-8 JSON, an object, with the keys the tools read (``counts.samples``,
    ``counts.failures``, ``anchors.K``/``epsilon``/``source``, ``rules[].id``). Anything else is one
    BuildError naming the file, what is wrong, and ``fix`` (what to delete and re-run)."""
    path = Path(ds_dir) / "manifest.json"
    if not path.exists():
        raise BuildError(f"{ds_dir} has no manifest.json: it is not a complete dataset; {fix}")
    try:
        m = json.loads(path.read_text(encoding="utf-8"))
        if not isinstance(m, dict):
            raise ValueError(f"a JSON {type(m).__name__}, not an object: not a dataset manifest")
        counts, anchors, rules = m["counts"], m["anchors"], m["rules"]
        counts["samples"], counts["failures"], anchors["epsilon"], anchors["source"]  # noqa: B018
        int(anchors["K"]), [r["id"] for r in rules]  # noqa: B018
    except (OSError, ValueError, KeyError, TypeError) as exc:  # ValueError: JSON, UTF-8, K
        why = f"no {exc}" if isinstance(exc, KeyError) else (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise BuildError(f"{path} is unreadable ({type(exc).__name__}: {why}); {fix}") from None
    return m


def canonical_hash(obj) -> str:
    """sha256 of the canonical JSON (sorted keys, no whitespace) of ``obj``."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _hash_files(files: list[Path], root: Path) -> str:
    return canonical_hash([[str(f.relative_to(root)), file_sha256(f)] for f in sorted(files)])


def dataroot_identity(dataroot: Path, version: str) -> dict:
    """{"version", "tables", "maps"}: hashes of the table JSONs and the map-expansion/prediction JSONs.

    Also parses every map JSON, so a corrupt one is reported here, before anything is written.
    """
    table_dir = dataroot / version
    tables = sorted(table_dir.glob("*.json"))
    if not tables:
        raise BuildError(f"no table JSONs in {table_dir}: is --dataroot a nuScenes root holding {version}/?")
    maps = sorted((dataroot / "maps" / "expansion").glob("*.json"))
    pred = dataroot / "maps" / "prediction" / "prediction_scenes.json"
    if not maps:
        raise BuildError(
            f"no map-expansion JSONs in {dataroot / 'maps' / 'expansion'}: install the nuScenes map expansion (v1.3) there"
        )
    if not pred.exists():
        raise BuildError(f"{pred} is missing: the prediction challenge split ships with the map expansion")
    for f in [*maps, pred]:
        try:
            with open(f) as fh:
                json.load(fh)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise BuildError(f"corrupt map JSON {f}: {exc}; restore the file (re-download or regenerate the world)") from None
    return {"version": version, "tables": _hash_files(tables, dataroot), "maps": _hash_files([*maps, pred], dataroot)}


def dataset_id(identity: dict, anchors_sha: str, rules: list[tuple[str, str]], raster: dict,
               settings: dict | None = None) -> str:
    """``ds-`` + 12 hex of the hash over every input and setting that changes the dataset's content:
    the dataroot identity (tables and maps), the anchors' bytes, the rules (id, sha256), the
    raster config, the schema version and ``settings``, the content-changing build settings
    (:func:`pipeline.labelling.plan.content_settings`: ``--limit``, ``--seed``, ``--chunk-size``,
    the anchor settings). Settings at their defaults are left out of the hash (an empty
    ``settings`` adds nothing), so the ids of default builds stay stable: the same as before the
    settings were hashed."""
    payload = {
        "dataroot": identity,
        "anchors": anchors_sha,
        "rules": sorted([list(r) for r in rules]),
        "raster": raster,
        "schema_version": ARTIFACT_SCHEMA_VERSION,
    }
    if settings:
        payload["settings"] = settings
    return "ds-" + canonical_hash(payload)[:12]


def library_versions() -> dict:
    out = {"python": platform.python_version()}
    for dist in ("numpy", "shapely", "nuscenes-devkit", "pyarrow", "dask", "distributed", "duckdb"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    return out


def utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")
