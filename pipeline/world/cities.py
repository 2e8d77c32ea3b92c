"""The four map layouts (real nuScenes location names; geometry inside [60, 340] m).

* ``boston-seaport``: right-hand traffic on a 3x3 grid of blocks. Signalised junctions along the
  two avenues (2 lanes per direction), all-way stop signs at the corners, a mid-block crossing
  and a car park.
* ``singapore-onenorth``: left-hand traffic; a curved main road with T-junctions (stop-sign
  stems), a yield-controlled slip-road merge, a signalised crossroads and a car park.
* ``singapore-queenstown``: left-hand traffic around a four-arm roundabout (yield on entry,
  clockwise circulation) fed by curved roads, plus a priority T-junction with a yield stem.
* ``singapore-hollandvillage``: left-hand traffic; a signalised five-leg junction, curved
  approaches, a stop-controlled T-junction and a mid-block crossing.

Maps are pure functions of their name (no seed), so map tokens are stable across worlds.
"""

from __future__ import annotations

import math
from functools import cache

from pipeline.world.geometry import Path, Prim, straight
from pipeline.world.mapbuild import Junction, MapBuilder, WorldMap

LOCATIONS = (
    "boston-seaport",
    "singapore-onenorth",
    "singapore-queenstown",
    "singapore-hollandvillage",
)
LANE = 3.5


def _seg(
    b: MapBuilder,
    key: str,
    p0,
    p1,
    ja: Junction | None,
    jb: Junction | None,
    trim_a: float,
    trim_b: float,
    n_fwd=1,
    n_bwd=1,
    speed=12.0,
    midblock=(),
):
    """A straight road from point p0 to p1 trimmed by the junction sizes at both ends."""
    dx, dy = p1[0] - p0[0], p1[1] - p0[1]
    length = math.hypot(dx, dy)
    yaw = math.atan2(dy, dx)
    c, s = dx / length, dy / length
    start = (p0[0] + trim_a * c, p0[1] + trim_a * s, yaw)
    return b.road(
        key, straight(start, length - trim_a - trim_b), n_fwd, n_bwd, speed, ja, jb, midblock
    )


def boston() -> MapBuilder:
    b = MapBuilder("boston-seaport", drive="right")
    xs = ys = (110.0, 200.0, 290.0)
    avenue = {200.0}  # the middle row and column are 2+2-lane avenues
    J = {}
    for ix, x in enumerate(xs):
        for iy, y in enumerate(ys):
            on_avenue = x in avenue or y in avenue
            J[ix, iy] = b.junction(
                f"J{ix}{iy}",
                "signal" if on_avenue else "stop",
                cycle=(16.0 if (x in avenue and y in avenue) else 12.0, 3.0, 2.0),
            )

    def half(n):
        return n * LANE

    def trim(x_road_lanes: int) -> float:  # junction half size along an arm
        return half(x_road_lanes) + 6.0

    lanes_col = {x: (2 if x in avenue else 1) for x in xs}
    lanes_row = {y: (2 if y in avenue else 1) for y in ys}
    # East-west roads (rows) between junctions and to the map edge.
    for iy, y in enumerate(ys):
        n = lanes_row[y]
        _seg(
            b,
            f"row{iy}_w",
            (64.0, y),
            (xs[0], y),
            None,
            J[0, iy],
            0,
            trim(lanes_col[xs[0]]),
            n,
            n,
            13.0,
        )
        for ix in range(2):
            mid = (45.0,) if (iy == 1 and ix == 0) else ()
            _seg(
                b,
                f"row{iy}_{ix}",
                (xs[ix], y),
                (xs[ix + 1], y),
                J[ix, iy],
                J[ix + 1, iy],
                trim(lanes_col[xs[ix]]),
                trim(lanes_col[xs[ix + 1]]),
                n,
                n,
                13.0,
                midblock=mid,
            )
        _seg(
            b,
            f"row{iy}_e",
            (xs[2], y),
            (336.0, y),
            J[2, iy],
            None,
            trim(lanes_col[xs[2]]),
            0,
            n,
            n,
            13.0,
        )
    for ix, x in enumerate(xs):
        n = lanes_col[x]
        _seg(
            b,
            f"col{ix}_s",
            (x, 64.0),
            (x, ys[0]),
            None,
            J[ix, 0],
            0,
            trim(lanes_row[ys[0]]),
            n,
            n,
            13.0,
        )
        for iy in range(2):
            mid = (45.0,) if (ix == 2 and iy == 1) else ()
            _seg(
                b,
                f"col{ix}_{iy}",
                (x, ys[iy]),
                (x, ys[iy + 1]),
                J[ix, iy],
                J[ix, iy + 1],
                trim(lanes_row[ys[iy]]),
                trim(lanes_row[ys[iy + 1]]),
                n,
                n,
                12.0,
                midblock=mid,
            )
        _seg(
            b,
            f"col{ix}_n",
            (x, ys[2]),
            (x, 336.0),
            J[ix, 2],
            None,
            trim(lanes_row[ys[2]]),
            0,
            n,
            n,
            12.0,
        )
    b.carpark("lot_sw", (152.0, 142.0), 0.0, 36.0, 18.0)
    b.carpark("lot_ne", (248.0, 250.0), math.pi / 2, 30.0, 16.0)
    return b


def onenorth() -> MapBuilder:
    """Left-hand traffic: a curved main road W->E with T-junctions and a yield slip merge."""
    b = MapBuilder("singapore-onenorth", drive="left")
    # Main road: from the west edge, straight, a long left curve, then straight to a signalised
    # crossroads and on to the east edge.
    ja = b.junction("T1", "priority")  # T-junction, stop-sign stem from the south
    ja.arm_controls["stem1"] = "stop"
    jx = b.junction("X1", "signal", cycle=(14.0, 3.0, 2.0))
    jm = b.junction("M1", "priority", crossings=False)  # slip-road merge
    jm.arm_controls["slip"] = "yield"

    y0 = 120.0
    r1 = b.road("main_w", straight((64.0, y0, 0.0), 66.0), 1, 1, 13.0, None, ja)  # ends x=130
    # T1 spans x in [130, 150]; stem comes from the south.
    r2 = b.road(
        "main_c",
        Path(
            (150.0, y0, 0.0),
            [Prim(0.0, 12.0), Prim(1 / 90.0, 90.0 * math.radians(40)), Prim(0.0, 20.0)],
        ),
        1,
        1,
        13.0,
        ja,
        jx,
    )
    x, y, yaw = r2.path.end
    # Crossroads X1 centred 9 m beyond the end of main_c along its heading.
    c, s = math.cos(yaw), math.sin(yaw)
    cx, cy = x + 9.0 * c, y + 9.0 * s
    b.road("main_e", straight((cx + 9.0 * c, cy + 9.0 * s, yaw), 70.0), 1, 1, 13.0, jx, jm)
    ex, ey, eyaw = b.roads[-1].path.end
    # The merge: main continues through M1 to the map edge; the slip road joins from the left.
    b.road(
        "main_out",
        straight((ex + 14.0 * math.cos(eyaw), ey + 14.0 * math.sin(eyaw), eyaw), 24.0),
        1,
        1,
        13.0,
        jm,
        None,
    )
    # Slip road: one-way, approaching M1 from the north-west at a shallow angle (left side, LHT).
    mx, my = ex + 7.0 * math.cos(eyaw), ey + 7.0 * math.sin(eyaw)
    sy = eyaw - math.radians(35)  # heading of the slip road
    sx0, sy0 = (
        mx - 9.0 * math.cos(sy) - 52.0 * math.cos(sy),
        my - 9.0 * math.sin(sy) - 52.0 * math.sin(sy),
    )
    sx0 += -6.0 * math.sin(eyaw)
    sy0 += 6.0 * math.cos(eyaw)
    b.road("slip", straight((sx0, sy0, sy), 52.0), 1, 0, 10.0, None, jm)
    # Stem of T1 from the south.
    b.road("stem1", straight((140.0, 64.0, math.pi / 2), y0 - 64.0 - 10.0), 1, 1, 10.0, None, ja)
    # Cross road of X1: north and south arms.
    nyaw = yaw + math.pi / 2
    b.road(
        "x_n",
        straight((cx + 10.0 * math.cos(nyaw), cy + 10.0 * math.sin(nyaw), nyaw), 60.0),
        1,
        1,
        11.0,
        jx,
        None,
    )
    b.road(
        "x_s",
        straight((cx - 70.0 * math.cos(nyaw), cy - 70.0 * math.sin(nyaw), nyaw), 60.0),
        1,
        1,
        11.0,
        None,
        jx,
    )
    r1.midblock.append(35.0)
    b.carpark("lot", (100.0, 150.0), 0.0, 34.0, 16.0)
    return b


def queenstown() -> MapBuilder:
    """Left-hand traffic: a roundabout (clockwise, yield on entry) with curved approaches."""
    b = MapBuilder("singapore-queenstown", drive="left")
    cx, cy, R = 200.0, 200.0, 24.0
    half_gap = math.radians(18)
    arms = [0.0, math.pi / 2, math.pi, 3 * math.pi / 2]
    Js = []
    for k in range(len(arms)):
        Js.append(b.junction(f"R{k}", "priority", crossings=False, roundabout=True))
    # Ring roads: clockwise (LHT) from junction k (angle th_k) to junction k+1 (angle th_k - 90deg).
    for k, th in enumerate(arms):
        a0 = th - half_gap
        a1 = th - math.pi / 2 + half_gap
        start = (cx + R * math.cos(a0), cy + R * math.sin(a0), a0 - math.pi / 2)
        length = R * (a0 - a1)
        jn = Js[(k - 1) % 4]  # arms are CCW ordered; clockwise goes to the previous index
        b.road(f"ring{k}", Path(start, [Prim(-1.0 / R, length)]), 1, 0, 8.0, Js[k], jn)
    # Radial arms: two-way, yield on entry.
    for k, th in enumerate(arms):
        j = Js[k]
        j.arm_controls[f"arm{k}"] = "yield"
        r0 = R + 12.0
        far = 200.0 - 64.0 - 4.0
        L = far - r0
        if k in (0, 2):
            # Curved approach: straight, gentle S-bend, straight; it still ends radially.
            p = Path(
                (cx + r0 * math.cos(th), cy + r0 * math.sin(th), th),
                [
                    Prim(0.0, 20.0),
                    Prim(1 / 100.0, 25.0),
                    Prim(-1 / 100.0, 25.0),
                    Prim(0.0, L - 70.0),
                ],
            )
            b.road(f"arm{k}", p.reversed(), 1, 1, 12.0, None, j, midblock=(35.0,) if k == 0 else ())
        else:
            p = straight(
                (cx + (r0 + L) * math.cos(th), cy + (r0 + L) * math.sin(th), th + math.pi), L
            )
            b.road(f"arm{k}", p, 1, 1, 12.0, None, j)
    b.carpark("lot", (260.0, 150.0), 0.0, 30.0, 16.0)
    return b


def hollandvillage() -> MapBuilder:
    """Left-hand traffic: a signalised five-leg junction, curved approaches, a stop-sign T."""
    b = MapBuilder("singapore-hollandvillage", drive="left")
    cx, cy = 200.0, 200.0
    j5 = b.junction("X5", "signal", cycle=(11.0, 3.0, 2.0))
    jt = b.junction("T1", "priority")
    jt.arm_controls["e_link"] = "stop"
    angles = [0.0, math.radians(72), math.radians(144), math.radians(216), math.radians(288)]
    r0 = 16.0
    for k, th in enumerate(angles):
        L = 100.0 if k != 0 else 60.0
        if k == 0:
            # East arm leads to the T-junction.
            p = straight((cx + r0 * math.cos(th), cy + r0 * math.sin(th), th), L)
            b.road("e_link", p, 1, 1, 12.0, j5, jt)
        elif k in (1, 3):
            # Curved arm: straight then a gentle curve.
            p = Path(
                (cx + r0 * math.cos(th), cy + r0 * math.sin(th), th),
                [Prim(0.0, 30.0), Prim(1 / 120.0, 50.0), Prim(0.0, 20.0)],
            )
            b.road(f"leg{k}", p, 1, 1, 12.0, j5, None)
        else:
            p = straight((cx + r0 * math.cos(th), cy + r0 * math.sin(th), th), L)
            b.road(f"leg{k}", p, 1, 1, 12.0, j5, None, midblock=(50.0,) if k == 2 else ())
    ex, ey, _ = b.roads[0].path.end
    tx = ex + 10.0
    b.road(
        "t_n", straight((tx, ey + 10.0, math.pi / 2), 336.0 - ey - 10.0 - 6.0), 1, 1, 12.0, jt, None
    )
    b.road("t_s", straight((tx, 70.0, math.pi / 2), ey - 10.0 - 70.0), 1, 1, 12.0, None, jt)
    del tx
    b.carpark("lot", (150.0, 280.0), 0.0, 30.0, 16.0)
    return b


_BUILDERS = {
    "boston-seaport": boston,
    "singapore-onenorth": onenorth,
    "singapore-queenstown": queenstown,
    "singapore-hollandvillage": hollandvillage,
}


@cache
def build_map(name: str) -> WorldMap:
    """The built map of a location (cached per process)."""
    return _BUILDERS[name]().build()
