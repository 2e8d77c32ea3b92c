"""Behaviour invariants of a generated world, measured from the tables through the devkit.

These are the properties the rule labels rely on; the tests assert them on the mini world and
``python -m pipeline.world.checks DATAROOT [VERSION]`` reports them for any world:

* ``overlaps``: pairs of vehicle boxes (parked ones included) that overlap in a sample.
* ``stop_sign``: passes over a STOP_SIGN line; ``not_stopped`` = passes with no annotation
  below 0.5 m/s within 3 s before the box reaches the line, excluding recorded rolling stops;
  ``stop_gaps_m``: how far before the line polygon the box stood when stopped.
* ``crossing_occupied`` / ``crossing_occupied_vehicle_near``: (sample, crossing) pairs with a
  pedestrian on the crossing / and a vehicle within 10 m (how often the invariant is exercised).
* ``crossing_conflicts``: (vehicle, sample) pairs where a vehicle box intersects a ped crossing
  whose polygon contains a pedestrian centre, excluding recorded violations.
* ``lane_side``: moving vehicles on two-way roads, counted by side of the road divider they
  drive on relative to their heading (``right``/``left``) per city.
"""

from __future__ import annotations

import json
import math
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from pipeline.devkit import city_of
from pipeline.world import SIDE_DIR
from pipeline.world.geometry import box_corners


def _yaw(q) -> float:
    w, _x, _y, z = q
    return 2.0 * math.atan2(z, w)


def _map_polys(nmap, layer: str, kind: str | None = None) -> list[tuple[dict, Polygon]]:
    out = []
    for rec in getattr(nmap, layer):
        if kind is not None and rec.get("stop_line_type") != kind:
            continue
        out.append((rec, nmap.extract_polygon(rec["polygon_token"])))
    return out


def approaches(x: float, y: float, yaw: float, line_poly: Polygon) -> bool:
    """True if a vehicle centred at (x, y) with heading ``yaw`` drives across the stop line: it
    heads along the line's short axis and its centre lies in the line's lateral span (the
    approach's lanes). This excludes long vehicles sweeping over a line while turning."""
    xy = np.asarray(line_poly.minimum_rotated_rectangle.exterior.coords)[:4]
    e1, e2 = xy[1] - xy[0], xy[2] - xy[1]
    short, long_ = (e1, e2) if np.linalg.norm(e1) < np.linalg.norm(e2) else (e2, e1)
    hd = np.array([math.cos(yaw), math.sin(yaw)])
    if abs(hd @ short) / np.linalg.norm(short) < 0.7:
        return False
    u = long_ / np.linalg.norm(long_)
    c = np.asarray(line_poly.centroid.coords[0])
    return abs((np.array([x, y]) - c) @ u) <= np.linalg.norm(long_) / 2 + 0.3


def signal_passes(nusc, dataroot: str | Path, location: str = "boston-seaport") -> dict:
    """Vehicles whose box reaches a TRAFFIC_LIGHT stop line (first contact between two samples),
    counted by the hidden phase of that line's light at the earlier sample."""
    from pipeline.devkit import load_map

    side = Path(dataroot) / SIDE_DIR
    phases = json.loads((side / "signal_phases.json").read_text())
    runners = {
        (v["instance_token"], s)
        for v in json.loads((side / "violations.json").read_text())
        if v["kind"] in ("red_light", "amber_late")
        for s in v["sample_tokens"]
    }
    nmap = load_map(dataroot, location)
    lines = [
        (sl, nmap.extract_polygon(sl["polygon_token"]))
        for sl in nmap.stop_line
        if sl["stop_line_type"] == "TRAFFIC_LIGHT"
    ]
    out = {"green": 0, "amber": 0, "red": 0, "red_recorded": 0, "examples": []}
    for sc in load_tracks(nusc).values():
        if sc["location"] != location:
            continue
        prev: dict = {}
        for i, boxes in enumerate(sc["boxes"]):
            cur = {
                b[0]: b for b in boxes if b[1].startswith("vehicle.") and b[7] != "vehicle.parked"
            }
            for inst, b in cur.items():
                p = prev.get(inst)
                if p is None:
                    continue
                poly = shapely.polygons(
                    box_corners(
                        np.array([b[2]]),
                        np.array([b[3]]),
                        np.array([b[4]]),
                        np.array([b[6]]),
                        np.array([b[5]]),
                    )
                )[0]
                ppoly = shapely.polygons(
                    box_corners(
                        np.array([p[2]]),
                        np.array([p[3]]),
                        np.array([p[4]]),
                        np.array([p[6]]),
                        np.array([p[5]]),
                    )
                )[0]
                for sl, line in lines:
                    if (
                        poly.intersects(line)
                        and not ppoly.intersects(line)
                        and approaches(b[2], b[3], b[4], line)
                    ):
                        state = phases[sc["samples"][i - 1]][sl["traffic_light_tokens"][0]]
                        if state == "red" and (
                            {(inst, sc["samples"][i]), (inst, sc["samples"][i - 1])} & runners
                        ):
                            out["red_recorded"] += 1
                        else:
                            out[state] += 1
                            if state == "red" and len(out["examples"]) < 5:
                                out["examples"].append((sc["name"], i, inst))
            prev = cur
    return out


def load_tracks(nusc) -> dict[str, dict]:
    """scene token -> {"samples": [tokens], "boxes": per sample list of (instance, cat, x, y, yaw, w, l, attr)}."""
    attr_name = {a["token"]: a["name"] for a in nusc.attribute}
    scenes = {}
    for sc in nusc.scene:
        toks, t = [], sc["first_sample_token"]
        while t:
            toks.append(t)
            t = nusc.get("sample", t)["next"]
        scenes[sc["token"]] = {
            "name": sc["name"],
            "samples": toks,
            "location": nusc.get("log", sc["log_token"])["location"],
        }
    per_sample = defaultdict(list)
    for a in nusc.sample_annotation:
        w, length, _h = a["size"]
        attrs = [attr_name[t] for t in a["attribute_tokens"]]
        per_sample[a["sample_token"]].append(
            (
                a["instance_token"],
                a["category_name"],
                a["translation"][0],
                a["translation"][1],
                _yaw(a["rotation"]),
                w,
                length,
                attrs[0] if attrs else "",
            )
        )
    for sc in scenes.values():
        sc["boxes"] = [per_sample.get(t, []) for t in sc["samples"]]
    return scenes


def check_world(
    dataroot: str | Path, version: str = "v1.0-mini", max_scenes: int | None = None
) -> dict:
    from pipeline.devkit import load_map, load_nuscenes

    dataroot = str(dataroot)
    nusc = load_nuscenes(dataroot, version)
    side = Path(dataroot) / SIDE_DIR
    violations = json.loads((side / "violations.json").read_text())
    viol_pairs = {(v["instance_token"], s) for v in violations for s in v["sample_tokens"]}
    viol_inst = defaultdict(set)
    for v in violations:
        viol_inst[v["kind"]].add(v["instance_token"])
    maps = {}
    scenes = load_tracks(nusc)
    res = {
        "overlaps": 0,
        "overlap_examples": [],
        "stop_sign": {
            "passes": 0,
            "stopped": 0,
            "rolling_recorded": 0,
            "not_stopped": 0,
            "stop_gaps_m": [],  # box-to-line distance where each stopped pass stood closest
            "examples": [],
        },
        "crossing_conflicts": 0,
        "crossing_occupied": 0,  # (sample, crossing) pairs with a pedestrian on the crossing
        "crossing_occupied_vehicle_near": 0,  # ... and a vehicle box within 10 m of it
        "crossing_conflicts_recorded": 0,
        "crossing_examples": [],
        "lane_side": {"boston": {"right": 0, "left": 0}, "singapore": {"right": 0, "left": 0}},
    }
    for n_sc, sc in enumerate(scenes.values()):
        if max_scenes is not None and n_sc >= max_scenes:
            break
        loc = sc["location"]
        if loc not in maps:
            nm = load_map(dataroot, loc)
            maps[loc] = {
                "stop": _map_polys(nm, "stop_line", "STOP_SIGN"),
                "cross": [p for _, p in _map_polys(nm, "ped_crossing")],
                "dividers": [nm.extract_line(r["line_token"]) for r in nm.road_divider],
                "junctions": [
                    nm.extract_polygon(r["polygon_token"])
                    for r in nm.road_segment
                    if r["is_intersection"]
                ],
            }
        m = maps[loc]
        cross_tree = shapely.STRtree(m["cross"]) if m["cross"] else None
        div_tree = shapely.STRtree(m["dividers"]) if m["dividers"] else None
        junction_union = shapely.union_all(m["junctions"]) if m["junctions"] else None
        city = city_of(loc)
        track: dict[str, list] = defaultdict(
            list
        )  # instance -> [(sample idx, x, y, yaw, w, l, polygon)]
        for i, boxes in enumerate(sc["boxes"]):
            veh = [b for b in boxes if b[1].startswith("vehicle.")]
            peds = [b for b in boxes if b[1].startswith("human.")]
            if veh:
                arr = np.array([b[2:7] for b in veh], dtype=np.float64)
                polys = shapely.polygons(
                    box_corners(arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 4], arr[:, 3])
                )
                tree = shapely.STRtree(polys)
                a_idx, b_idx = tree.query(polys, predicate="intersects")
                for a, b in zip(a_idx, b_idx, strict=True):
                    if a < b and shapely.area(shapely.intersection(polys[a], polys[b])) > 0.01:
                        res["overlaps"] += 1
                        if len(res["overlap_examples"]) < 5:
                            res["overlap_examples"].append((sc["name"], i, veh[a][0], veh[b][0]))
                for b, poly in zip(veh, polys, strict=True):
                    track[b[0]].append((i, b[2], b[3], b[4], b[5], b[6], poly, b[7]))
                # Crossings occupied by a pedestrian.
                if cross_tree is not None and peds:
                    pts = shapely.points([(p[2], p[3]) for p in peds])
                    _, c_idx = cross_tree.query(pts, predicate="within")
                    for c in set(int(x) for x in c_idx):
                        res["crossing_occupied"] += 1
                        near = shapely.dwithin(polys, m["cross"][c], 10.0)
                        res["crossing_occupied_vehicle_near"] += int(near.any())
                        hit = shapely.intersects(polys, m["cross"][c])
                        for k in np.nonzero(hit)[0]:
                            key = (veh[k][0], sc["samples"][i])
                            if key in viol_pairs:
                                res["crossing_conflicts_recorded"] += 1
                            else:
                                res["crossing_conflicts"] += 1
                                if len(res["crossing_examples"]) < 5:
                                    res["crossing_examples"].append((sc["name"], i, veh[k][0]))
        # Stop signs and lane side, per vehicle track.
        for inst, tr in track.items():
            tr.sort(key=lambda r: r[0])
            moving = [r for r in tr if r[7] != "vehicle.parked"]
            if not moving:
                continue
            speeds = [math.nan] + [
                math.hypot(b[1] - a[1], b[2] - a[2]) / 0.5 if b[0] == a[0] + 1 else math.nan
                for a, b in zip(tr, tr[1:], strict=False)
            ]
            for _rec, line_poly in m["stop"]:
                hits = [k for k, r in enumerate(tr) if r[6].intersects(line_poly)]
                if not hits:
                    continue
                k = hits[0]
                if k < 4:  # approach observed for less than 2 s: the stop may predate the track
                    continue
                if not approaches(tr[k][1], tr[k][2], tr[k][3], line_poly):
                    continue
                if line_poly.distance(shapely.Point(tr[k - 2][1], tr[k - 2][2])) > 25:
                    continue
                res["stop_sign"]["passes"] += 1
                window = range(max(1, k - 6), k + 1)
                gaps = [tr[j][6].distance(line_poly) for j in window if speeds[j] < 0.5]
                if gaps and min(gaps) < 3.0:
                    res["stop_sign"]["stopped"] += 1
                    res["stop_sign"]["stop_gaps_m"].append(round(min(gaps), 3))
                elif inst in viol_inst["rolling_stop"]:
                    res["stop_sign"]["rolling_recorded"] += 1
                else:
                    res["stop_sign"]["not_stopped"] += 1
                    if len(res["stop_sign"]["examples"]) < 5:
                        res["stop_sign"]["examples"].append(
                            (sc["name"], inst, [round(speeds[j], 2) for j in window])
                        )
            if div_tree is None:
                continue
            for j, r in enumerate(tr):
                if not speeds[j] > 2.0:
                    continue
                p = shapely.Point(r[1], r[2])
                if junction_union is not None and junction_union.buffer(3.0).contains(p):
                    continue
                idx = div_tree.nearest(p)
                line: LineString = m["dividers"][int(idx)]
                if line.distance(p) > 7.5:
                    continue
                s = line.project(p)
                a, b = (
                    line.interpolate(max(s - 0.5, 0)),
                    line.interpolate(min(s + 0.5, line.length)),
                )
                tx, ty = b.x - a.x, b.y - a.y
                hx, hy = math.cos(r[3]), math.sin(r[3])
                if tx * hx + ty * hy < 0:
                    tx, ty = -tx, -ty
                q = line.interpolate(s)
                cross = tx * (p.y - q.y) - ty * (p.x - q.x)
                res["lane_side"][city]["left" if cross > 0 else "right"] += 1
    res["violations"] = {k: len(v) for k, v in viol_inst.items()}
    return res


if __name__ == "__main__":
    root = sys.argv[1]
    ver = sys.argv[2] if len(sys.argv) > 2 else "v1.0-mini"
    print(json.dumps(check_world(root, ver), indent=1, default=str))
