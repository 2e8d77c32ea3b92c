"""World presets: which real scene names, which table version, how dense the traffic is.

``get_prediction_challenge_split`` keeps only scene names that appear in the devkit's hard-coded
split lists, so every preset uses real names: ``mini`` the 10 v1.0-mini scenes, ``small`` a
deterministic selection of 154 trainval names covering all three prediction splits
(64 ``train`` = train[200:], 18 ``train_val`` = train[:200], 72 ``val``: the test role), ``full`` all 850 trainval names.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from nuscenes.utils import splits

from pipeline.world.cities import LOCATIONS

# Boston three times as often as each Singapore map (nuScenes is ~55 % Boston).
LOCATION_CYCLE = (
    "boston-seaport",
    "singapore-onenorth",
    "boston-seaport",
    "singapore-queenstown",
    "boston-seaport",
    "singapore-hollandvillage",
)
assert set(LOCATION_CYCLE) == set(LOCATIONS)


@dataclass(frozen=True)
class SceneSpec:
    name: str
    split: str  # devkit split the name belongs to: mini_train | mini_val | train | train_val | val
    location: str


@dataclass(frozen=True)
class Preset:
    name: str
    version: str
    scenes: tuple[SceneSpec, ...]
    pred_stride: int  # keep a prediction token every `pred_stride` eligible samples of an agent
    annot_radius_m: float = 75.0
    sim: dict = field(default_factory=dict)  # SimConfig overrides

    def describe(self) -> str:
        from collections import Counter

        c = Counter(s.split for s in self.scenes)
        return f"{self.name}: {len(self.scenes)} scenes ({', '.join(f'{k} {v}' for k, v in sorted(c.items()))}), {self.version}"


def _assign(names: list[str], split: str) -> list[SceneSpec]:
    return [
        SceneSpec(n, split, LOCATION_CYCLE[i % len(LOCATION_CYCLE)]) for i, n in enumerate(names)
    ]


def _mini() -> Preset:
    scenes = _assign(list(splits.mini_train), "mini_train") + _assign(
        list(splits.mini_val), "mini_val"
    )
    return Preset("mini", "v1.0-mini", tuple(scenes), pred_stride=1)


def _trainval(
    n_train: int | None,
    n_train_val: int | None,
    n_val: int | None,
    name: str,
    stride: int,
    radius: float,
) -> Preset:
    train, train_val, val = list(splits.train[200:]), list(splits.train[:200]), list(splits.val)

    def pick(xs: list[str], n: int | None) -> list[str]:  # evenly spaced, deterministic
        return xs if n is None else xs[:: max(1, len(xs) // n)][:n]

    scenes = (
        _assign(pick(train, n_train), "train")
        + _assign(pick(train_val, n_train_val), "train_val")
        + _assign(pick(val, n_val), "val")
    )
    return Preset(name, "v1.0-trainval", tuple(scenes), pred_stride=stride, annot_radius_m=radius)


PRESETS = {
    "mini": _mini,
    # 72 test scenes (the devkit's `val` list, every other name): ~3.5k test samples, enough for
    # the paired statistics of `shift-train experiment` to resolve a ~2 % difference in minADE_1
    # (results/README.md); training and validation stay at 64 + 18 scenes.
    "small": lambda: _trainval(64, 18, 72, "small", 5, 75.0),
    "full": lambda: _trainval(None, None, None, "full", 3, 70.0),
}


def get_preset(name: str) -> Preset:
    if name not in PRESETS:
        raise KeyError(name)
    return PRESETS[name]()
