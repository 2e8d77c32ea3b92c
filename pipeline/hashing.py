"""The sha256 of a file, read in blocks: the one helper the rule loader (a rule's ``.py``) and the
labelling manifest (the dataroot's tables and maps, an ``--anchors-pkl``) share."""

from __future__ import annotations

import hashlib
from pathlib import Path


def file_sha256(path: Path | str, block: int = 1 << 20) -> str:
    """Hex sha256 of the bytes of ``path``."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(block):
            h.update(chunk)
    return h.hexdigest()
