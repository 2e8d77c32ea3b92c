"""nuScenes v1.0 table records for a simulated scene, plus the global tables.

Only the fields the devkit reads are written (``NuScenes`` loads the 13 mandatory tables of
``generate.MANDATORY_TABLES`` and resolves the map, log, instance/category and sensor
references at load; the prediction helper and the map API read a few fields more), with realistic values: 32-hex tokens, microsecond timestamps, quaternions
[w, x, y, z], sizes [w, l, h], one LIDAR_TOP key frame per sample with its ego pose.
"""

from __future__ import annotations

import hashlib
import math

from pipeline.world.presets import Preset, SceneSpec

BASE_TIMESTAMP_US = 1_531_281_439_800_013  # a July 2018 time, like the real logs
SAMPLE_PERIOD_US = 500_000
FUTURE_SAMPLES = 12  # 6 s at 2 Hz

CATEGORIES = [
    ("animal", "All animals"),
    ("human.pedestrian.adult", "Adult subcategory."),
    ("human.pedestrian.child", "Child subcategory."),
    ("human.pedestrian.construction_worker", "Construction worker"),
    ("human.pedestrian.personal_mobility", "A small electric or self-propelled vehicle."),
    ("human.pedestrian.police_officer", "Police officer."),
    ("human.pedestrian.stroller", "Strollers."),
    ("human.pedestrian.wheelchair", "Wheelchairs."),
    ("movable_object.barrier", "Temporary road barrier."),
    ("movable_object.debris", "Movable object that is left on the driveable surface."),
    ("movable_object.pushable_pullable", "Objects that a pedestrian may push or pull."),
    ("movable_object.trafficcone", "All types of traffic cone."),
    ("static_object.bicycle_rack", "Area for bicycles."),
    ("vehicle.bicycle", "Human or electric powered 2-wheeled vehicle."),
    ("vehicle.bus.bendy", "Bendy bus."),
    ("vehicle.bus.rigid", "Rigid bus."),
    ("vehicle.car", "Vehicle designed primarily for personal use."),
    ("vehicle.construction", "Vehicles primarily designed for construction."),
    ("vehicle.emergency.ambulance", "All types of ambulances."),
    ("vehicle.emergency.police", "All types of police vehicles."),
    ("vehicle.motorcycle", "Gasoline or electric powered 2-wheeled vehicle."),
    ("vehicle.trailer", "Any vehicle trailer."),
    ("vehicle.truck", "Vehicles primarily designed to haul cargo."),
]
ATTRIBUTES = [
    ("vehicle.moving", "Vehicle is moving."),
    ("vehicle.stopped", "Vehicle, with a driver/rider in/on it, is currently stationary."),
    (
        "vehicle.parked",
        "Vehicle is stationary (usually for longer duration) with no immediate intent to move.",
    ),
    ("cycle.with_rider", "There is someone riding a bicycle or motorcycle."),
    ("cycle.without_rider", "There is NO one riding a bicycle or motorcycle."),
    ("pedestrian.sitting_lying_down", "The human is sitting or lying down."),
    ("pedestrian.standing", "The human is standing."),
    ("pedestrian.moving", "The human is moving."),
]
VISIBILITY = [("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100")]
MAP_HASHES = {
    "singapore-onenorth": "53992ee3023e5494b90c316c183be829",
    "singapore-hollandvillage": "37819e65e09e5547b8a3ceaefba56bb2",
    "singapore-queenstown": "93406b464a165eaba6d9de76ca09f5da",
    "boston-seaport": "36092f0b03a857c6a3403e25b4b7aab3",
}
LIDAR_SENSOR_TOKEN = "dc8b396651c05aedbb9cdaae573bb567"


def tok(*parts) -> str:
    return hashlib.md5("/".join(map(str, parts)).encode()).hexdigest()


def quat(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def global_tables(preset: Preset, logs_by_location: dict[str, list[str]]) -> dict[str, list[dict]]:
    return {
        "category": [
            {"token": tok("category", n), "name": n, "description": d} for n, d in CATEGORIES
        ],
        "attribute": [
            {"token": tok("attribute", n), "name": n, "description": d} for n, d in ATTRIBUTES
        ],
        "visibility": [
            {"token": t, "level": lv, "description": f"visibility of whole object is {lv}"}
            for t, lv in VISIBILITY
        ],
        "sensor": [{"token": LIDAR_SENSOR_TOKEN, "channel": "LIDAR_TOP", "modality": "lidar"}],
        "map": [
            {
                "token": MAP_HASHES[loc],
                "log_tokens": logs_by_location.get(loc, []),
                "category": "semantic_prior",
                "filename": f"maps/{MAP_HASHES[loc]}.png",
            }
            for loc in MAP_HASHES
        ],
    }


#: The tables written per scene (the rest are global: category, attribute, visibility, sensor, map).
SCENE_TABLES = ("log", "scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "instance", "sample_annotation")


def scene_tables(spec: SceneSpec, scene_idx: int, sim: dict, preset: Preset, seed: int) -> dict:
    """Records of one scene: tables, prediction tokens, violations, signal phases, stats."""
    key = (seed, spec.name)
    frames = sim["frames"]
    n = len(frames)
    scene_token = tok("scene", *key)
    log_token = tok("log", *key)
    cs_token = tok("calibrated_sensor", *key)
    t0 = BASE_TIMESTAMP_US + scene_idx * 3_600_000_000
    sample_tokens = [tok("sample", *key, i) for i in range(n)]
    stamps = [t0 + i * SAMPLE_PERIOD_US for i in range(n)]
    out: dict[str, list] = {k: [] for k in SCENE_TABLES}
    out["log"].append(
        {
            "token": log_token,
            "logfile": f"n015-synthetic-{spec.name}",
            "vehicle": "n015",
            "date_captured": "2018-07-11",
            "location": spec.location,
        }
    )
    out["calibrated_sensor"].append(
        {
            "token": cs_token,
            "sensor_token": LIDAR_SENSOR_TOKEN,
            "translation": [0.943713, 0.0, 1.84023],
            "rotation": [0.7077955, -0.0069, 0.0086, -0.7063],
            "camera_intrinsic": [],
        }
    )
    out["scene"].append(
        {
            "token": scene_token,
            "name": spec.name,
            "log_token": log_token,
            "nbr_samples": n,
            "first_sample_token": sample_tokens[0],
            "last_sample_token": sample_tokens[-1],
            "description": f"synthetic {spec.location} traffic, seed {seed}",
        }
    )
    sd_tokens = [tok("sample_data", *key, i) for i in range(n)]
    for i in range(n):
        out["sample"].append(
            {
                "token": sample_tokens[i],
                "timestamp": stamps[i],
                "scene_token": scene_token,
                "prev": sample_tokens[i - 1] if i else "",
                "next": sample_tokens[i + 1] if i + 1 < n else "",
            }
        )
        ego = next(a for a in frames[i]["agents"] if a["ego"])
        out["ego_pose"].append(
            {
                "token": sd_tokens[i],
                "timestamp": stamps[i],
                "translation": [ego["x"], ego["y"], 0.0],
                "rotation": quat(ego["yaw"]),
            }
        )
        out["sample_data"].append(
            {
                "token": sd_tokens[i],
                "sample_token": sample_tokens[i],
                "ego_pose_token": sd_tokens[i],
                "calibrated_sensor_token": cs_token,
                "timestamp": stamps[i],
                "fileformat": "pcd",
                "is_key_frame": True,
                "height": 0,
                "width": 0,
                "filename": f"samples/LIDAR_TOP/{spec.name}__LIDAR_TOP__{stamps[i]}.pcd.bin",
                "prev": sd_tokens[i - 1] if i else "",
                "next": sd_tokens[i + 1] if i + 1 < n else "",
            }
        )

    # Visible tracks: agents within the annotation radius of the ego, split into contiguous runs.
    r2 = preset.annot_radius_m**2
    runs: dict[int, list[list[tuple[int, dict]]]] = {}
    for i, fr in enumerate(frames):
        ego = next(a for a in fr["agents"] if a["ego"])
        for a in fr["agents"]:
            if a["ego"] or (a["x"] - ego["x"]) ** 2 + (a["y"] - ego["y"]) ** 2 > r2:
                continue
            lst = runs.setdefault(a["id"], [])
            if lst and lst[-1][-1][0] == i - 1:
                lst[-1].append((i, a))
            else:
                lst.append([(i, a)])
    cat_tok = {n: tok("category", n) for n, _ in CATEGORIES}
    attr_tok = {n: tok("attribute", n) for n, _ in ATTRIBUTES}
    pred_tokens: list[str] = []
    instance_of: dict[tuple[int, int], str] = {}  # (agent id, frame) -> instance token
    ann_of: dict[tuple[int, int], str] = {}
    for aid in sorted(runs):
        for r_idx, run in enumerate(runs[aid]):
            inst = tok("instance", *key, aid, r_idx)
            anns = [tok("ann", *key, aid, i) for i, _ in run]
            cat = run[0][1]["cat"]
            out["instance"].append(
                {
                    "token": inst,
                    "category_token": cat_tok[cat],
                    "nbr_annotations": len(run),
                    "first_annotation_token": anns[0],
                    "last_annotation_token": anns[-1],
                }
            )
            for k, (i, a) in enumerate(run):
                ego = next(e for e in frames[i]["agents"] if e["ego"])
                dist = math.hypot(a["x"] - ego["x"], a["y"] - ego["y"])
                w, length, h = a["size"]
                out["sample_annotation"].append(
                    {
                        "token": anns[k],
                        "sample_token": sample_tokens[i],
                        "instance_token": inst,
                        "visibility_token": "4" if dist < 40 else "3",
                        "attribute_tokens": [attr_tok[a["attr"]]] if a.get("attr") else [],
                        "translation": [round(a["x"], 4), round(a["y"], 4), round(h / 2, 4)],
                        "size": [round(w, 3), round(length, 3), round(h, 3)],
                        "rotation": [round(q, 6) for q in quat(a["yaw"])],
                        "prev": anns[k - 1] if k else "",
                        "next": anns[k + 1] if k + 1 < len(run) else "",
                        "num_lidar_pts": int(max(1, 4000 * w * h / (dist + 5) ** 2)),
                        "num_radar_pts": 0,
                    }
                )
                instance_of[aid, i] = inst
                ann_of[aid, i] = anns[k]
            if cat.startswith("vehicle.") and run[0][1].get("attr") != "vehicle.parked":
                phase = int(tok("stride", *key, aid, r_idx)[:6], 16) % preset.pred_stride
                for k, (i, _a) in enumerate(run):
                    if (
                        k >= 1
                        and k + FUTURE_SAMPLES <= len(run) - 1
                        and (k + phase) % preset.pred_stride == 0
                    ):
                        pred_tokens.append(f"{inst}_{sample_tokens[i]}")

    violations, unobserved = [], 0
    for v in sim["violations"]:
        frames_in = [i for i in range(n) if v["t0"] - 1e-6 <= i * 0.5 <= v["t1"] + 1e-6]
        by_inst: dict[str, list[str]] = {}
        for i in frames_in:
            inst = instance_of.get((v["agent"], i))
            if inst is not None:
                by_inst.setdefault(inst, []).append(sample_tokens[i])
        if not by_inst:
            unobserved += 1
        for inst, toks in by_inst.items():
            violations.append(
                {
                    "scene": spec.name,
                    "instance_token": inst,
                    "sample_tokens": toks,
                    "kind": v["kind"],
                    "t0_s": round(v["t0"], 2),
                    "t1_s": round(v["t1"], 2),
                }
            )
    phases = {sample_tokens[i]: fr["signals"] for i, fr in enumerate(frames) if fr["signals"]}
    stats = {
        "annotations": len(out["sample_annotation"]),
        "instances": len(out["instance"]),
        "prediction_tokens": len(pred_tokens),
        "violations": len(violations),
        "violations_unobserved": unobserved,
    }
    return {
        "tables": out,
        "prediction": {spec.name: pred_tokens},
        "violations": violations,
        "signal_phases": phases,
        "stats": stats,
    }
