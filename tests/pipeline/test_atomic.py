"""pipeline.atomic: every file written through it is fsynced before it is renamed into place, so
a ``.done.json`` marker (written after its part) never reaches the disk before the part's bytes."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from pipeline.atomic import atomic_target, atomic_write_bytes
from pipeline.labelling.anchors import AnchorSet, save_anchors
from pipeline.labelling.cache import write_marker, write_npy_atomic, write_parquet_atomic


@pytest.fixture
def disk_log(monkeypatch):
    """[("fsync", file name) | ("replace", temp name, final name)] in the order they happen."""
    log: list[tuple[str, ...]] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        log.append(("fsync", Path(os.readlink(f"/proc/self/fd/{fd}")).name))
        return real_fsync(fd)

    def replace(src, dst):
        log.append(("replace", Path(src).name, Path(dst).name))
        return real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    return log


def _fsynced_before_renamed(log) -> dict[str, bool]:
    """{final name: its temp file was fsynced before the rename}."""
    synced: set[str] = set()
    out = {}
    for ev in log:
        if ev[0] == "fsync":
            synced.add(ev[1])
        else:
            out[ev[2]] = ev[1] in synced
    return out


def test_a_part_is_fsynced_before_its_rename_and_its_marker(tmp_path, disk_log):
    part = tmp_path / "labels" / "part-00000.parquet"
    write_parquet_atomic(pa.table({"x": [1, 2, 3]}), part)
    write_marker(part, 3, [])
    write_npy_atomic(np.zeros((2, 4, 4, 3), np.uint8), tmp_path / "rasters" / "mini_train-00000.npy")
    save_anchors(AnchorSet(np.zeros((2, 12, 2), np.float32), 1.0, "set-cover"), tmp_path / "base")
    with atomic_target(tmp_path / "plain.bin") as tmp:
        tmp.write_bytes(b"written by a library that only takes a path")
    atomic_write_bytes(tmp_path / "bytes.json", b"{}")
    assert _fsynced_before_renamed(disk_log) == {
        "part-00000.parquet": True, "part-00000.done.json": True, "mini_train-00000.npy": True,
        "anchors.npy": True, "anchors.json": True, "plain.bin": True, "bytes.json": True,
    }
    renamed = [ev[2] for ev in disk_log if ev[0] == "replace"]
    assert renamed.index("part-00000.parquet") < renamed.index("part-00000.done.json")
    assert not [p for p in tmp_path.rglob(".*tmp-*")]  # no temp file left
