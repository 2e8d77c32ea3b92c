"""Prediction samples of the challenge split: pose, state vector, future, roles.

One row per ``<instance_token>_<sample_token>`` of ``get_prediction_challenge_split`` for each
split of the version (v1.0-mini: mini_train, mini_val; v1.0-trainval: train, train_val, val).

State-vector NaN policy (the devkit's values are backward differences over the previous
annotation, so the first annotation of a track has NaN velocity and yaw rate and the first two
have NaN acceleration): a NaN becomes 0.0 -- what the paper's code feeds the network -- and the
fact is kept in ``state_nan_mask`` (bit 0 velocity, bit 1 acceleration, bit 2 yaw rate) so a
model can tell "0 because unknown" from "0 because stopped".
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

from pipeline.devkit import VERSION_SPLITS, city_of  # noqa: F401 (VERSION_SPLITS: re-exported)
from pipeline.labelling.anchors import NUM_STEPS

#: Split -> role (train / val / test) as defined in ARTIFACTS.md; mini_train is split further.
SPLIT_ROLE: dict[str, str] = {
    "mini_train": "train",
    "train": "train",
    "train_val": "val",
    "mini_val": "test",
    "val": "test",
}

#: Share of mini_train scenes that become the validation role on v1.0-mini.
MINI_VAL_FRACTION = 0.2

FUTURE_SECONDS = 6.0

NAN_VELOCITY, NAN_ACCELERATION, NAN_YAW_RATE = 1, 2, 4


def sanitize_state(velocity, acceleration, yaw_rate) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Apply the NaN policy to [N] state arrays.

    Returns:
        (velocity, acceleration, yaw_rate) float32 [N] with NaN -> 0.0, and the int8 [N] mask
        (bit 0 velocity was NaN, bit 1 acceleration, bit 2 yaw rate).
    """
    v = np.asarray(velocity, dtype=np.float64)
    a = np.asarray(acceleration, dtype=np.float64)
    w = np.asarray(yaw_rate, dtype=np.float64)
    mask = (
        np.isnan(v).astype(np.int8) * NAN_VELOCITY
        + np.isnan(a).astype(np.int8) * NAN_ACCELERATION
        + np.isnan(w).astype(np.int8) * NAN_YAW_RATE
    ).astype(np.int8)
    clean = [np.nan_to_num(x, nan=0.0).astype(np.float32) for x in (v, a, w)]
    return clean[0], clean[1], clean[2], mask


def mini_val_scenes(scene_names: list[str], seed: int, fraction: float = MINI_VAL_FRACTION) -> set[str]:
    """The seeded ``fraction`` of mini_train scenes (at least one when there are >= 2) used as val."""
    names = sorted(set(scene_names))
    if len(names) < 2:
        return set()
    n_val = max(1, int(round(fraction * len(names))))
    return set(random.Random(seed).sample(names, n_val))


@dataclass
class SampleTable:
    """Columns of samples.parquet before the anchor-dependent columns (see ARTIFACTS.md)."""

    token: list[str] = field(default_factory=list)
    instance_token: list[str] = field(default_factory=list)
    sample_token: list[str] = field(default_factory=list)
    split: list[str] = field(default_factory=list)
    role: list[str] = field(default_factory=list)
    location: list[str] = field(default_factory=list)
    city: list[str] = field(default_factory=list)
    scene_name: list[str] = field(default_factory=list)
    timestamp_us: list[int] = field(default_factory=list)
    x: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)
    yaw: list[float] = field(default_factory=list)
    velocity: np.ndarray | None = None
    acceleration: np.ndarray | None = None
    yaw_rate: np.ndarray | None = None
    state_nan_mask: np.ndarray | None = None
    future: np.ndarray | None = None  # float32 [N, 12, 2]

    def __len__(self) -> int:
        return len(self.token)

    def role_array(self) -> np.ndarray:
        return np.asarray(self.role, dtype=object)


@dataclass
class Failure:
    token: str
    stage: str
    error_type: str
    message: str
    split: str = ""
    rule: str = ""


FAILURE_SCHEMA = pa.schema(
    [
        ("token", pa.string()),
        ("stage", pa.string()),
        ("error_type", pa.string()),
        ("message", pa.string()),
        ("split", pa.string()),
        ("rule", pa.string()),
    ]
)


def failures_table(failures: list[Failure]) -> pa.Table:
    cols = {name: [getattr(f, name) for f in failures] for name in FAILURE_SCHEMA.names}
    return pa.table(cols, schema=FAILURE_SCHEMA)


def split_tokens(dataroot: str, version: str, limit: int | None = None) -> list[tuple[str, str]]:
    """[(split, token)] over the version's challenge splits, in split then file order.

    ``limit``: keep at most ``limit`` tokens of each split: every ``len // limit``-th token of the
    split's token list (file order, scene after scene), the first ``limit`` of those (quick builds,
    tests, benches). An even stride over tokens, not a per-scene selection: a scene with few
    tokens may get none.
    """
    from pipeline.devkit import prediction_split

    out: list[tuple[str, str]] = []
    for split in VERSION_SPLITS[version]:
        toks = prediction_split(split, dataroot)
        if limit:
            toks = toks[:: max(1, len(toks) // limit)][:limit]
        out += [(split, tok) for tok in toks]
    return out


def collect_samples(nusc, helper, dataroot: str, version: str, seed: int, progress=None, limit: int | None = None) -> tuple[SampleTable, list[Failure]]:
    """Build the sample table for every challenge-split token.

    A token whose annotation is missing or whose future is shorter than 6 s is not a usable
    prediction sample: it is left out of the table and recorded as a failure (stage "samples").
    """
    from nuscenes.eval.common.utils import quaternion_yaw
    from pyquaternion import Quaternion

    pairs = split_tokens(dataroot, version, limit)
    scene_of_sample: dict[str, str] = {}
    for scene in nusc.scene:
        tok = scene["first_sample_token"]
        while tok:
            scene_of_sample[tok] = scene["name"]
            tok = nusc.get("sample", tok)["next"]
    location_of_scene = {s["name"]: nusc.get("log", s["log_token"])["location"] for s in nusc.scene}
    val_scenes: set[str] = set()
    if version == "v1.0-mini":
        train_scenes = [scene_of_sample.get(t.split("_")[1], "") for sp, t in pairs if sp == "mini_train"]
        val_scenes = mini_val_scenes([s for s in train_scenes if s], seed)

    tab = SampleTable()
    failures: list[Failure] = []
    vel, acc, yr, fut = [], [], [], []
    for split, token in pairs:
        try:
            inst, samp = token.split("_")
            ann = helper.get_sample_annotation(inst, samp)
            future = np.asarray(
                helper.get_future_for_agent(inst, samp, FUTURE_SECONDS, in_agent_frame=True), dtype=np.float32
            )
            if future.shape != (NUM_STEPS, 2):
                raise ValueError(f"future has shape {future.shape}, expected ({NUM_STEPS}, 2) (track shorter than 6 s)")
            v = helper.get_velocity_for_agent(inst, samp)
            a = helper.get_acceleration_for_agent(inst, samp)
            w = helper.get_heading_change_rate_for_agent(inst, samp)
            scene_name = scene_of_sample[samp]
        except Exception as exc:  # recorded, never dropped silently
            failures.append(Failure(token, "samples", type(exc).__name__, str(exc)[:500], split))
            if progress is not None:
                progress()
            continue
        location = location_of_scene[scene_name]
        role = SPLIT_ROLE[split]
        if split == "mini_train" and scene_name in val_scenes:
            role = "val"
        tab.token.append(token)
        tab.instance_token.append(inst)
        tab.sample_token.append(samp)
        tab.split.append(split)
        tab.role.append(role)
        tab.location.append(location)
        tab.city.append(city_of(location))
        tab.scene_name.append(scene_name)
        tab.timestamp_us.append(int(nusc.get("sample", samp)["timestamp"]))
        tab.x.append(float(ann["translation"][0]))
        tab.y.append(float(ann["translation"][1]))
        tab.yaw.append(float(quaternion_yaw(Quaternion(ann["rotation"]))))
        vel.append(v)
        acc.append(a)
        yr.append(w)
        fut.append(future)
        if progress is not None:
            progress()
    tab.velocity, tab.acceleration, tab.yaw_rate, tab.state_nan_mask = sanitize_state(vel, acc, yr)
    tab.future = np.stack(fut).astype(np.float32) if fut else np.zeros((0, NUM_STEPS, 2), np.float32)
    return tab, failures
