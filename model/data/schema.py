"""The artifact contract as the model package reads it (ARTIFACTS.md is the definition).

``pipeline/labelling/schema.py`` carries the same ``ARTIFACT_SCHEMA_VERSION``; a test checks
that both agree with ARTIFACTS.md. ``model`` never imports ``pipeline``, hence the copy of the
names here.
"""

from __future__ import annotations

ARTIFACT_SCHEMA_VERSION = 1

MANIFEST_NAME = "manifest.json"
ANCHORS_NAME = "anchors.npy"
ANCHORS_META_NAME = "anchors.json"
SAMPLES_NAME = "samples.parquet"
LABELS_DIR = "labels"
RASTERS_DIR = "rasters"
FAILURES_NAME = "failures.parquet"

SAMPLE_COLUMNS: tuple[str, ...] = (
    "sample_idx", "token", "instance_token", "sample_token", "split", "role", "location", "city",
    "scene_name", "timestamp_us", "x", "y", "yaw", "velocity", "acceleration", "yaw_rate",
    "state_nan_mask", "future", "gt_class", "gt_distance", "raster_file", "raster_row",
)
#: Columns the dataset needs from samples.parquet.
REQUIRED_SAMPLE_COLUMNS: tuple[str, ...] = (
    "sample_idx", "token", "split", "role", "location", "city", "velocity", "acceleration",
    "yaw_rate", "future", "gt_class", "raster_file", "raster_row",
)
LABEL_COLUMNS: tuple[str, ...] = ("sample_idx", "token", "rule_hash", "n_compliant", "active", "compliant")
LABEL_PARTITIONS: tuple[str, ...] = ("split", "rule")
STATE_COLUMNS: tuple[str, ...] = ("velocity", "acceleration", "yaw_rate")
ROLES: tuple[str, ...] = ("train", "val", "test")
FUTURE_STEPS = 12

#: Default rule sets (a manifest's ``rule_sets`` takes precedence); "unified" = all rules.
RULE_SETS: dict[str, tuple[str, ...]] = {
    "drivability": ("drivable_area",),
    "stop": ("red_light", "right_of_way", "pedestrian_crossing"),
}
