"""Atomic file writes: the one implementation every `pipeline` writer of a single file uses.

A file is written to a hidden sibling temp name (pyarrow and DuckDB globs skip dot-files),
fsynced and `os.replace`d into place, so a reader sees the old file or the new one, never half a
file, and a file's content is on disk before its name is (a ``.done.json`` marker, written
after its part, is never durable before the part's bytes); the temp file is removed if the write
fails. The directory is not fsynced. An OS error (disk full, read-only, ...) names the file
that was being written, not its temp name.

The exception is a directory published as a whole: the world generator
(:mod:`pipeline.world.generate`) writes its files plainly into a hidden temp directory and
renames the directory onto ``--out`` when every file is written, so no file needs a rename of
its own there.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import uuid
from collections.abc import Generator
from pathlib import Path

_ERRNO_IN_TEXT = re.compile(r"\[errno (\d+)\]", re.IGNORECASE)  # pyarrow: "Detail: [errno 28] ..."


def tmp_path_for(path: Path) -> Path:
    """A hidden, unique sibling temp name for ``path``."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")


def _naming(exc: OSError, path: Path) -> OSError:
    """``exc`` as an OSError of the same errno that names ``path``. Writers that lose the errno
    get it back: pyarrow's "[errno 28]" in its text; numpy's short write ("N requested and M
    written", errno None) is a full disk."""
    code = exc.errno
    if code is None and (m := _ERRNO_IN_TEXT.search(str(exc))):
        code = int(m.group(1))
    if code is None and "requested and" in str(exc) and "written" in str(exc):
        code = errno.ENOSPC
    if code is None:
        return OSError(None, str(exc), str(path))
    return OSError(code, exc.strerror or os.strerror(code), str(path))


@contextlib.contextmanager
def atomic_target(path: Path) -> Generator[Path]:
    """Yield a temp sibling of ``path`` to write (and close); when the block ends it is fsynced
    and renamed onto ``path``; it is removed when the block raises. An OS error is re-raised
    naming ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = tmp_path_for(path)
    try:
        yield tmp
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise _naming(exc, path) from exc
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: Path, data: bytes) -> None:
    with atomic_target(path) as tmp, open(tmp, "wb") as fh:  # fsynced by atomic_target
        fh.write(data)


def atomic_write_json(path: Path, obj, *, indent: int = 2, sort_keys: bool = True) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=indent, sort_keys=sort_keys) + "\n").encode())
