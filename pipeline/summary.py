"""A dataset summary read back through the devkit: what `make demo` prints about the world.

Everything here goes through `NuScenes` and `get_prediction_challenge_split`, so it works the
same on the embedded world and on real nuScenes; the violation counts come from the embedded
world's side file (`shift_world/violations.json`) and are absent on real data.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

SPLITS = {"v1.0-mini": ("mini_train", "mini_val"), "v1.0-trainval": ("train", "train_val", "val")}


@dataclass
class DatasetSummary:
    version: str
    scenes_per_city: dict[str, int]
    samples: int
    annotations: int
    instances: int
    tokens: dict[tuple[str, str], int]  # (split, city) -> prediction tokens
    violations: dict[str, int] = field(default_factory=dict)


def city_of(location: str) -> str:
    return "boston" if location.startswith("boston") else "singapore"


def summarize(dataroot: Path | str, version: str) -> DatasetSummary:
    from nuscenes.eval.prediction.splits import get_prediction_challenge_split
    from nuscenes.nuscenes import NuScenes

    if version not in SPLITS:
        raise ValueError(f"unknown version {version!r}; use one of {sorted(SPLITS)}")
    nusc = NuScenes(version=version, dataroot=str(dataroot), verbose=False)
    scene_city = {}
    for scene in nusc.scene:
        scene_city[scene["token"]] = city_of(nusc.get("log", scene["log_token"])["location"])
    sample_city = {s["token"]: scene_city[s["scene_token"]] for s in nusc.sample}
    tokens: Counter = Counter()
    for split in SPLITS[version]:
        for tok in get_prediction_challenge_split(split, dataroot=str(dataroot)):
            tokens[(split, sample_city[tok.split("_", 1)[1]])] += 1
    viol_path = Path(dataroot) / "shift_world" / "violations.json"
    violations = Counter(v["kind"] for v in json.loads(viol_path.read_text())) if viol_path.exists() else Counter()
    return DatasetSummary(
        version=version,
        scenes_per_city=dict(Counter(scene_city.values())),
        samples=len(nusc.sample),
        annotations=len(nusc.sample_annotation),
        instances=len(nusc.instance),
        tokens=dict(tokens),
        violations=dict(violations),
    )


def render(summary: DatasetSummary):
    """A rich renderable of the summary."""
    from rich.console import Group
    from rich.table import Table

    head = Table(title=f"{summary.version}: read back through nuscenes-devkit", show_header=False)
    head.add_row("scenes", ", ".join(f"{c} {n}" for c, n in sorted(summary.scenes_per_city.items())))
    head.add_row("samples / annotations / instances", f"{summary.samples} / {summary.annotations} / {summary.instances}")
    head.add_row("violations recorded", ", ".join(f"{k} {v}" for k, v in sorted(summary.violations.items())) or "none")
    tok = Table(title="prediction tokens (get_prediction_challenge_split)")
    cities = sorted({c for _, c in summary.tokens})
    tok.add_column("split")
    for c in cities:
        tok.add_column(c, justify="right")
    tok.add_column("total", justify="right")
    for split in SPLITS[summary.version]:
        row = [summary.tokens.get((split, c), 0) for c in cities]
        tok.add_row(split, *map(str, row), str(sum(row)))
    return Group(head, tok)
