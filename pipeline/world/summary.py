"""A world's summary read back through the devkit (what ``make demo`` prints).

``python -m pipeline.world.summary DATAROOT [VERSION]`` prints scenes, samples, annotations,
prediction tokens per split and city, and the recorded violations per kind.
"""

from __future__ import annotations

import json
import sys
from collections import Counter
from pathlib import Path

from pipeline.devkit import VERSION_SPLITS, city_of
from pipeline.world import SIDE_DIR


def summarize_world(dataroot: str | Path, version: str | None = None) -> dict:
    from pipeline.devkit import load_nuscenes, prediction_split

    dataroot = Path(dataroot)
    if version is None:
        version = next((v for v in VERSION_SPLITS if (dataroot / v).is_dir()), None)
        if version is None:
            raise FileNotFoundError(f"no v1.0-mini or v1.0-trainval tables under {dataroot}")
    nusc = load_nuscenes(dataroot, version)
    city_of_scene = {}
    for sc in nusc.scene:
        loc = nusc.get("log", sc["log_token"])["location"]
        city_of_scene[sc["token"]] = city_of(loc)
    pred: dict[str, dict[str, int]] = {}
    for split in VERSION_SPLITS.get(version, ()):
        c = Counter()
        for token in prediction_split(split, dataroot):
            sample = nusc.get("sample", token.split("_")[1])
            c[city_of_scene[sample["scene_token"]]] += 1
        pred[split] = dict(c)
    side = dataroot / SIDE_DIR
    violations = (
        json.loads((side / "violations.json").read_text())
        if (side / "violations.json").exists()
        else []
    )
    world = json.loads((side / "world.json").read_text()) if (side / "world.json").exists() else {}
    return {
        "dataroot": str(dataroot),
        "version": version,
        "preset": world.get("preset"),
        "seed": world.get("seed"),
        "scenes": len(nusc.scene),
        "scenes_per_city": dict(Counter(city_of_scene.values())),
        "samples": len(nusc.sample),
        "instances": len(nusc.instance),
        "annotations": len(nusc.sample_annotation),
        "prediction_tokens": pred,
        "violations": dict(Counter(v["kind"] for v in violations)),
    }


def format_summary(s: dict) -> str:
    lines = [
        f"world {s['dataroot']} ({s['version']}, preset {s['preset']}, seed {s['seed']})",
        f"  scenes {s['scenes']} ({', '.join(f'{k} {v}' for k, v in sorted(s['scenes_per_city'].items()))}), "
        f"samples {s['samples']}, instances {s['instances']}, annotations {s['annotations']}",
    ]
    for split, c in s["prediction_tokens"].items():
        lines.append(
            f"  prediction tokens {split:<10} {sum(c.values()):>6}  ({', '.join(f'{k} {v}' for k, v in sorted(c.items()))})"
        )
    viol = s["violations"]
    lines.append(
        f"  violations recorded {sum(viol.values())}"
        + (f" ({', '.join(f'{k} {v}' for k, v in sorted(viol.items()))})" if viol else "")
    )
    return "\n".join(lines)


if __name__ == "__main__":
    print(format_summary(summarize_world(sys.argv[1], sys.argv[2] if len(sys.argv) > 2 else None)))
