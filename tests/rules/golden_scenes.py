"""Build RuleContexts from the golden-scene JSON files (no devkit).

Scene format (``golden/<name>.json``)::

    {"rule": "<rule id>", "description": "...", "location": "boston-seaport",
     "map": {"<layer>": [{"token": "...", "rect": [xmin, ymin, xmax, ymax]            # or
                                   "polygon": [[x, y], ...], <record fields>}]},
     "target": {"category": "vehicle.car", "xy": [x, y], "yaw": rad, "size": [w, l, h],
                "speed": v, "history": [[x, y] now, [x, y] -0.5 s, [x, y] -1 s]},
     "agents": [{"token": "...", "category": "...", "xy": [x, y], "yaw": rad,
                 "size": [w, l, h], "history": [[x, y], ...]}],
     "anchors": [{"name": "...", "expected": true|false, "reason": "one line",
                  <one of> "speed": v [, "yaw_rate": w]            constant speed / turn rate
                           "s": [12 forward distances] [, "x": [12] or scalar]
                           "points": [[x, y] × 12]}]}           (agent frame: +y forward)

A target heading north (yaw = pi/2) makes the agent frame the global frame shifted to the
target, which keeps the scenes hand-computable.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from pipeline.rulekit.api import RuleContext
from pipeline.rulekit.context import DEFAULT_TIMES, build_from_parts, make_agents, make_target
from pipeline.rulekit.mapindex import map_index_from_geoms

GOLDEN_DIR = Path(__file__).parent / "golden"


def scene_paths() -> list[Path]:
    return sorted(GOLDEN_DIR.glob("*.json"))


def _records(recs: list[dict]) -> list[dict]:
    out = []
    for r in recs:
        r = dict(r)
        if "rect" in r:
            x0, y0, x1, y1 = r.pop("rect")
            r["polygon"] = [[x0, y0], [x1, y0], [x1, y1], [x0, y1]]
        out.append(r)
    return out


def anchor_points(spec: dict, times: np.ndarray = DEFAULT_TIMES) -> np.ndarray:
    """[12, 2] agent-frame points of one anchor spec."""
    if "points" in spec:
        pts = np.asarray(spec["points"], dtype=float)
    elif "s" in spec:
        s = np.asarray(spec["s"], dtype=float)
        x = np.broadcast_to(np.asarray(spec.get("x", 0.0), dtype=float), s.shape)
        pts = np.stack([x, s], axis=1)
    else:
        v, w = float(spec["speed"]), float(spec.get("yaw_rate", 0.0))
        if abs(w) < 1e-9:
            pts = np.stack([np.zeros_like(times), v * times], axis=1)
        else:
            pts = np.stack([(v / w) * (np.cos(w * times) - 1.0), (v / w) * np.sin(w * times)], axis=1)
    if pts.shape != (len(times), 2):
        raise ValueError(f"anchor {spec.get('name')}: expected {len(times)} points, got {pts.shape}")
    return pts


def _history(h, xy) -> np.ndarray:
    out = np.full((3, 2), np.nan)
    h = np.asarray(h if h is not None else [xy], dtype=float).reshape(-1, 2)
    out[: len(h)] = h[:3]
    return out


def load_scene(path: Path) -> tuple[dict, RuleContext]:
    scene = json.loads(Path(path).read_text())
    location = scene.get("location", "boston-seaport")
    m = map_index_from_geoms(location, {k: _records(v) for k, v in scene["map"].items()})
    t = scene["target"]
    target = make_target("target", "sample", t.get("category", "vehicle.car"), t["xy"], t["yaw"],
                         t.get("size", [2.0, 4.5, 1.6]), speed=t.get("speed", 0.0),
                         history_xy=_history(t.get("history"), t["xy"]))
    ags = scene.get("agents", [])
    agents = make_agents(
        [a["token"] for a in ags], [a["category"] for a in ags],
        np.array([a["xy"] for a in ags], dtype=float).reshape(-1, 2),
        np.array([a.get("yaw", 0.0) for a in ags], dtype=float),
        np.array([a.get("size", [2.0, 4.5, 1.6]) for a in ags], dtype=float).reshape(-1, 3),
        history_xy=np.array([_history(a.get("history"), a["xy"]) for a in ags]).reshape(-1, 3, 2),
    )
    anchors = np.stack([anchor_points(a) for a in scene["anchors"]])
    return scene, build_from_parts(location, m, target, agents, anchors)
