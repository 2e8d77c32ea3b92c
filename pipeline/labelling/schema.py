"""Arrow schemas of the artifact contract (ARTIFACTS.md is the human-readable definition).

``model/data/schema.py`` carries the same ``ARTIFACT_SCHEMA_VERSION``; a test checks both agree
with ARTIFACTS.md. Any change to a column, a file or a meaning bumps the version.
"""

from __future__ import annotations

import pyarrow as pa

ARTIFACT_SCHEMA_VERSION = 1

#: The rule sets (names, meaning, validation, the manifest's ``rule_sets`` grouping) are defined
#: once, in :mod:`pipeline.rulekit.rule_sets`.

SAMPLES_SCHEMA = pa.schema(
    [
        ("sample_idx", pa.int32()),
        ("token", pa.string()),
        ("instance_token", pa.string()),
        ("sample_token", pa.string()),
        ("split", pa.string()),
        ("role", pa.string()),
        ("location", pa.string()),
        ("city", pa.string()),
        ("scene_name", pa.string()),
        ("timestamp_us", pa.int64()),
        ("x", pa.float64()),
        ("y", pa.float64()),
        ("yaw", pa.float64()),
        ("velocity", pa.float32()),
        ("acceleration", pa.float32()),
        ("yaw_rate", pa.float32()),
        ("state_nan_mask", pa.int8()),
        ("future", pa.list_(pa.float32(), 24)),
        ("gt_class", pa.int16()),
        ("gt_distance", pa.float32()),
        ("raster_file", pa.string()),
        ("raster_row", pa.int32()),
    ]
)

#: Columns of one labels part file (the partition columns split/rule come from the path).
LABELS_SCHEMA = pa.schema(
    [
        ("sample_idx", pa.int32()),
        ("token", pa.string()),
        ("rule_hash", pa.string()),
        ("n_compliant", pa.int16()),
        ("active", pa.bool_()),
        ("compliant", pa.list_(pa.bool_())),
    ]
)


def labels_part_path(split: str, rule_id: str, shard: int) -> str:
    """Relative path of one labels part inside a dataset directory."""
    return f"labels/split={split}/rule={rule_id}/part-{shard:05d}.parquet"


def raster_file_name(split: str, shard: int) -> str:
    return f"{split}-{shard:05d}.npy"
