"""Atomic file writes: the one implementation every `pipeline` writer uses.

A file is written to a hidden sibling temp name (pyarrow and DuckDB globs skip dot-files),
fsynced and `os.replace`d into place, so a reader sees the old file or the new one, never half a
file; the temp file is removed if the write fails.
"""

from __future__ import annotations

import json
import os
import uuid
from pathlib import Path


def tmp_path_for(path: Path) -> Path:
    """A hidden, unique sibling temp name for ``path``."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path_for(path)
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_json(path: Path, obj, *, indent: int = 2, sort_keys: bool = True) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=indent, sort_keys=sort_keys) + "\n").encode())
