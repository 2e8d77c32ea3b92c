"""The artifact contract as the model package reads it (ARTIFACTS.md is the definition).

``pipeline/labelling/schema.py`` carries the same ``ARTIFACT_SCHEMA_VERSION``; a test checks
that both agree with ARTIFACTS.md. ``model`` never imports ``pipeline``, hence the copy of the
names here.
"""

from __future__ import annotations

import hashlib
from typing import Any

import numpy as np
import pyarrow as pa

ARTIFACT_SCHEMA_VERSION = 1

MANIFEST_NAME = "manifest.json"
ANCHORS_NAME = "anchors.npy"
ANCHORS_META_NAME = "anchors.json"
SAMPLES_NAME = "samples.parquet"
LABELS_DIR = "labels"
RASTERS_DIR = "rasters"
FAILURES_NAME = "failures.parquet"

#: Columns the dataset needs from samples.parquet.
REQUIRED_SAMPLE_COLUMNS: tuple[str, ...] = (
    "sample_idx", "token", "split", "role", "location", "city", "velocity", "acceleration",
    "yaw_rate", "future", "gt_class", "raster_file", "raster_row",
)
LABEL_PARTITIONS: tuple[str, ...] = ("split", "rule")
STATE_COLUMNS: tuple[str, ...] = ("velocity", "acceleration", "yaw_rate")
ROLES: tuple[str, ...] = ("train", "val", "test")
FUTURE_STEPS = 12


def anchors_sha256(anchors: Any) -> str:
    """sha256 of the anchors (a numpy array or a torch tensor) as contiguous float32 bytes: the
    pipeline's digest (manifest.json ``anchors.sha256``, anchors.json ``sha256``)."""
    a = anchors.detach().cpu().numpy() if hasattr(anchors, "detach") else np.asarray(anchors)
    return hashlib.sha256(np.ascontiguousarray(a, dtype=np.float32).tobytes()).hexdigest()


#: The rule sets of a build are its manifest's ``rule_sets`` (``{set: [rule ids]}``, written by
#: ``pipeline.rulekit.rule_sets``, the one definition); this package never hard-codes which rule is
#: in which set. It knows only the names of the paper's two sets, which the presets and Table IV's
#: ablation rows train on (``stage1.rule_sets``); a build without one of them is refused with the
#: sets it has (``model.rule_sets``). A test checks them against ``pipeline.rulekit.rule_sets``.
PAPER_RULE_SETS: tuple[str, ...] = ("drivability", "stop")
#: Not a set of the manifest: every rule of the build (``resolve_rules("unified")``).
UNIFIED = "unified"

#: Arrow types of the contract (ARTIFACTS.md; the same as pipeline/labelling/schema.py, copied
#: because ``model`` never imports ``pipeline``). ``model.data.validate`` checks files against them.
SAMPLE_TYPES: dict[str, pa.DataType] = {
    "sample_idx": pa.int32(), "token": pa.string(), "instance_token": pa.string(),
    "sample_token": pa.string(), "split": pa.string(), "role": pa.string(), "location": pa.string(),
    "city": pa.string(), "scene_name": pa.string(), "timestamp_us": pa.int64(), "x": pa.float64(),
    "y": pa.float64(), "yaw": pa.float64(), "velocity": pa.float32(), "acceleration": pa.float32(),
    "yaw_rate": pa.float32(), "state_nan_mask": pa.int8(), "future": pa.list_(pa.float32(), 2 * FUTURE_STEPS),
    "gt_class": pa.int16(), "gt_distance": pa.float32(), "raster_file": pa.string(), "raster_row": pa.int32(),
}
LABEL_TYPES: dict[str, pa.DataType] = {
    "sample_idx": pa.int32(), "token": pa.string(), "rule_hash": pa.string(), "n_compliant": pa.int16(),
    "active": pa.bool_(), "compliant": pa.list_(pa.bool_()),
}
#: The contract's column names, in order.
SAMPLE_COLUMNS: tuple[str, ...] = tuple(SAMPLE_TYPES)
LABEL_COLUMNS: tuple[str, ...] = tuple(LABEL_TYPES)
FAILURE_TYPES: dict[str, pa.DataType] = {
    "token": pa.string(), "stage": pa.string(), "error_type": pa.string(), "message": pa.string(),
    "split": pa.string(), "rule": pa.string(),
}
SPLITS: tuple[str, ...] = ("mini_train", "mini_val", "train", "train_val", "val")
CITIES: tuple[str, ...] = ("boston", "singapore")
RASTER_CHANNELS = 3
