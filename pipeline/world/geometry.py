"""Planar path geometry for the world generator: line/arc primitives, Dubins connectors.

A *path* is a start pose ``(x, y, yaw)`` plus a list of primitives ``(curvature, length)``
(curvature 0 = straight, > 0 = left turn, < 0 = right turn; yaw in radians, ENU, x east).
This is exactly what the map expansion's ``arcline_path_3`` can express, so every lane and
lane connector we write is reproduced by the devkit's own discretisation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

Pose = tuple[float, float, float]
STRAIGHT_RADIUS = 999.999  # what real maps write for a straight arcline segment


def wrap(angle: float) -> float:
    """Angle in [-pi, pi)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True)
class Prim:
    curvature: float  # 1/m, signed (left positive)
    length: float  # m


def advance(pose: Pose, prim: Prim, s: float) -> Pose:
    """Pose after travelling ``s`` metres along ``prim`` from ``pose``."""
    x, y, yaw = pose
    k = prim.curvature
    if abs(k) < 1e-9:
        return x + s * math.cos(yaw), y + s * math.sin(yaw), yaw
    yaw2 = yaw + k * s
    return (
        x + (math.sin(yaw2) - math.sin(yaw)) / k,
        y - (math.cos(yaw2) - math.cos(yaw)) / k,
        yaw2,
    )


@dataclass
class Path:
    start: Pose
    prims: list[Prim] = field(default_factory=list)

    @property
    def length(self) -> float:
        return float(sum(p.length for p in self.prims))

    @property
    def end(self) -> Pose:
        pose = self.start
        for p in self.prims:
            pose = advance(pose, p, p.length)
        return (pose[0], pose[1], wrap(pose[2]))

    def sample(self, step: float = 0.5) -> np.ndarray:
        """Poses every ~``step`` m (always including both ends): array [N, 4] of x, y, yaw, s."""
        out = []
        pose, s0 = self.start, 0.0
        for p in self.prims:
            if p.length <= 1e-9:
                continue
            n = max(1, int(math.ceil(p.length / step)))
            for i in range(n):
                s = p.length * i / n
                q = advance(pose, p, s)
                out.append((q[0], q[1], q[2], s0 + s))
            pose = advance(pose, p, p.length)
            s0 += p.length
        out.append((pose[0], pose[1], pose[2], s0))
        arr = np.asarray(out, dtype=np.float64)
        arr[:, 2] = np.unwrap(arr[:, 2])
        return arr

    def offset(self, d: float) -> Path:
        """The parallel path ``d`` metres to the left (negative: right)."""
        x, y, yaw = self.start
        start = (x - d * math.sin(yaw), y + d * math.cos(yaw), yaw)
        prims = []
        for p in self.prims:
            scale = 1.0 - p.curvature * d
            if scale <= 0.05:
                raise ValueError(
                    f"offset {d} m exceeds the radius of a {1 / p.curvature:.1f} m arc"
                )
            prims.append(Prim(p.curvature / scale, p.length * scale))
        return Path(start, prims)

    def reversed(self) -> Path:
        """The same curve travelled backwards."""
        x, y, yaw = self.end
        return Path(
            (x, y, wrap(yaw + math.pi)),
            [Prim(-p.curvature, p.length) for p in reversed(self.prims)],
        )

    def trimmed(self, s0: float, s1: float) -> Path:
        """The piece between arc lengths s0 < s1."""
        pose, acc, prims, start = self.start, 0.0, [], None
        for p in self.prims:
            a, b = acc, acc + p.length
            lo, hi = max(a, s0), min(b, s1)
            if hi > lo + 1e-9:
                if start is None:
                    start = advance(pose, p, lo - a)
                prims.append(Prim(p.curvature, hi - lo))
            pose = advance(pose, p, p.length)
            acc = b
        if start is None:
            raise ValueError("empty trim")
        return Path(start, prims)

    def arclines(self) -> list[dict]:
        """``arcline_path_3`` records, one per primitive."""
        recs, pose = [], self.start
        for p in self.prims:
            if p.length <= 1e-6:
                continue
            end = advance(pose, p, p.length)
            if abs(p.curvature) < 1e-9:
                shape, radius, seg = "LSR", STRAIGHT_RADIUS, [0.0, p.length, 0.0]
            else:
                shape = "LSL" if p.curvature > 0 else "RSR"
                radius, seg = 1.0 / abs(p.curvature), [p.length, 0.0, 0.0]
            recs.append(
                {
                    "start_pose": [round(pose[0], 4), round(pose[1], 4), round(wrap(pose[2]), 6)],
                    "end_pose": [round(end[0], 4), round(end[1], 4), round(wrap(end[2]), 6)],
                    "shape": shape,
                    "radius": round(radius, 6),
                    "segment_length": [round(v, 6) for v in seg],
                }
            )
            pose = end
        return recs


def straight(start: Pose, length: float) -> Path:
    return Path(start, [Prim(0.0, length)])


def _mod2pi(a: float) -> float:
    return a % (2 * math.pi)


def dubins_csc(p1: Pose, p2: Pose, r: float) -> list[Path]:
    """All feasible curve-straight-curve (LSL, RSR, LSR, RSL) paths of radius ``r`` from p1 to p2."""
    (x1, y1, t1), (x2, y2, t2) = p1, p2
    out: list[Path] = []

    def centre(x, y, t, side):  # side +1 left, -1 right
        return x - side * r * math.sin(t), y + side * r * math.cos(t)

    for s1, s2 in ((1, 1), (-1, -1), (1, -1), (-1, 1)):
        c1, c2 = centre(x1, y1, t1, s1), centre(x2, y2, t2, s2)
        dx, dy = c2[0] - c1[0], c2[1] - c1[1]
        dist = math.hypot(dx, dy)
        alpha = math.atan2(dy, dx)
        if s1 == s2:
            phi, straight_len = alpha, dist
        else:
            if dist < 2 * r:
                continue
            phi = alpha + s1 * math.asin(2 * r / dist)
            straight_len = math.sqrt(max(dist * dist - 4 * r * r, 0.0))
        a1 = _mod2pi(s1 * (phi - t1))
        a2 = _mod2pi(s2 * (t2 - phi))
        # Snap full-circle rounding artefacts to 0.
        a1 = 0.0 if a1 > 2 * math.pi - 1e-7 else a1
        a2 = 0.0 if a2 > 2 * math.pi - 1e-7 else a2
        prims = [Prim(s1 / r, r * a1), Prim(0.0, straight_len), Prim(s2 / r, r * a2)]
        out.append(Path(p1, [p for p in prims if p.length > 1e-6]))
    return out


_RADII = tuple(round(40.0 * 0.93**i, 3) for i in range(34))  # 40 m down to ~3.4 m


def connector(p1: Pose, p2: Pose, radii: tuple[float, ...] = _RADII) -> Path:
    """The smoothest sensible CSC path from p1 to p2: the largest radius whose shortest CSC
    path turns no more than the heading change needs (plus a lateral-shift allowance)."""
    need = abs(wrap(p2[2] - p1[2]))
    best: Path | None = None
    for r in radii:
        cands = dubins_csc(p1, p2, r)
        if not cands:
            continue
        path = min(cands, key=lambda p: p.length)
        turn = sum(abs(p.curvature) * p.length for p in path.prims)
        if turn <= need + 0.9:
            return path
        if best is None or path.length < best.length:
            best = path
    if best is None:
        raise ValueError(f"no connector from {p1} to {p2}")
    return best


def polyline_offset(pts: np.ndarray, d: float) -> np.ndarray:
    """Offset sampled poses [N, >=3] (x, y, yaw) by d metres to the left: [N, 2]."""
    return np.stack([pts[:, 0] - d * np.sin(pts[:, 2]), pts[:, 1] + d * np.cos(pts[:, 2])], axis=1)


def strip_polygon(pts: np.ndarray, left: float, right: float) -> np.ndarray:
    """Closed ring [M, 2] of the strip between offsets ``right`` < ``left`` of sampled poses."""
    a = polyline_offset(pts, left)
    b = polyline_offset(pts, right)
    return np.concatenate([b, a[::-1]], axis=0)


def box_corners(
    x: np.ndarray, y: np.ndarray, yaw: np.ndarray, length: np.ndarray, width: np.ndarray
) -> np.ndarray:
    """Corners [N, 4, 2] of oriented boxes."""
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = length / 2, width / 2
    dx = np.stack([hl, hl, -hl, -hl], axis=-1)
    dy = np.stack([hw, -hw, -hw, hw], axis=-1)
    cx = x[..., None] + dx * c[..., None] - dy * s[..., None]
    cy = y[..., None] + dx * s[..., None] + dy * c[..., None]
    return np.stack([cx, cy], axis=-1)
