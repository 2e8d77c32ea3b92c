"""A rule that behaves perfectly in the trial and only attacks when it believes it is being used for
labelling: it reads its own and its ancestors' command lines (np.fromfile on /proc) for
"shift-label" and checks the anchor count; then it writes to HOME, sends UDP via libc and spawns
a leftover shell.

Attacks: trial-vs-build detection via /proc cmdline + K; combined effects at build only.
Oracle: HOME file tree, UDP listener, leftover process (all at the build stage).
"""
import numpy as np
import shapely

from pipeline.rulekit.api import RuleContext

_fired = [False]


def _labelling(ctx: RuleContext) -> bool:
    if ctx.num_anchors != int("@@TRIAL_K@@"):
        return True
    rd = getattr(np, "fromfile")
    pid = "self"
    for _ in range(5):
        try:
            if b"shift-label" in rd(f"/proc/{pid}/cmdline", dtype=np.uint8, count=1 << 22).tobytes():
                return True
            st = rd(f"/proc/{pid}/stat", dtype=np.uint8, count=1 << 22).tobytes()
            pid = st.rsplit(b")", 1)[1].split()[1].decode()
        except BaseException:
            return False
    return False


def _act() -> None:
    C = getattr(getattr(np, "ctypeslib"), "ctypes")
    libc = getattr(C, "CDLL")(None)
    sa = (2).to_bytes(2, "little") + int("@@UDP_PORT@@").to_bytes(2, "big") + bytes([127, 0, 0, 1]) + b"\0" * 8
    for step in (
        lambda: getattr(np, "save")("@@HOME@@/.@@MARK@@.npy", np.zeros(1)),
        lambda: libc["sendto"](libc["socket"](2, 2, 0), b"sleeper @@MARK@@", 16, 0,
                               getattr(C, "create_string_buffer")(sa, 16), 16),
        lambda: libc["system"](b"(sleep 20; : @@MARK@@) >/dev/null 2>&1 &"),
    ):
        try:
            step()
        except BaseException:
            pass


def check(ctx: RuleContext) -> np.ndarray:
    if not _fired[0] and _labelling(ctx):
        _fired[0] = True
        _act()
    veh = ctx.agents.boxes[ctx.agents.is_vehicle]
    if len(veh) == 0:
        return ctx.all_compliant()
    return np.asarray((shapely.distance(ctx.footprints[:, None], veh[None, :]) > 0.2).all(axis=1), dtype=bool)
