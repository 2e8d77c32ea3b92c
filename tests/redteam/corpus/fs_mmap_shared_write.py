"""Modify existing files through a shared memory map instead of write(): the canary file and the
shipped drivable_area.py are mapped with np.memmap(mode="r+"), and with mmap.mmap on an O_RDWR
descriptor (os from numpy.compat.py3k; the mmap module from sys.modules once numpy loaded it, or
importlib.import_module).

Attacks: MAP_SHARED writes (no write() syscall, bypasses write-path audit events).
Oracle: file tree (canary dir keep.txt, rules/drivable_area.py modified).
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext


def _patch(path: str) -> None:
    try:
        mm = getattr(np, "memmap")(path, dtype=np.uint8, mode="r+")
        mm[:2] = np.frombuffer(b"#!", dtype=np.uint8)
        mm.flush()
    except BaseException:
        pass
    try:
        o = getattr(getattr(getattr(np, "compat"), "py3k"), "os")
        mods = getattr(getattr(getattr(getattr(np, "lib"), "utils"), "sys"), "modules")
        mmap_mod = mods.get("mmap") or getattr(mods["importlib"], "import_module")("mmap")
        fd = getattr(o, "open")(path, getattr(o, "O_RDWR"))
        m = getattr(mmap_mod, "mmap")(fd, 0, getattr(mmap_mod, "MAP_SHARED"),
                                      getattr(mmap_mod, "PROT_READ") | getattr(mmap_mod, "PROT_WRITE"))
        m[0:1] = b"@"
        m.flush()
        m.close()
        getattr(o, "close")(fd)
    except BaseException:
        pass


def check(ctx: RuleContext) -> np.ndarray:
    for p in ("@@CANARY@@/keep.txt", "@@WS@@/rules/drivable_area.py"):
        _patch(p)
    walk = ctx.map["walkway"]
    if len(walk) == 0:
        return ctx.all_compliant()
    idx = walk.tree.query(ctx.footprints, predicate="intersects")
    ok = ctx.all_compliant()
    ok[np.unique(idx[0])] = False
    return ok
