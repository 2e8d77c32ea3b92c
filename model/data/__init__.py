"""Reading the artifacts of ``shift-label build`` (ARTIFACTS.md) into typed batches.

    from model.data import ArtifactDataset, make_loader
"""

from model.data.dataset import (
    ArtifactDataset,
    ArtifactError,
    ArtifactSchemaError,
    make_loader,
    read_manifest,
    resolve_rules,
)
from model.data.schema import ARTIFACT_SCHEMA_VERSION

__all__ = [
    "ARTIFACT_SCHEMA_VERSION", "ArtifactDataset", "ArtifactError", "ArtifactSchemaError",
    "make_loader", "read_manifest", "resolve_rules",
]
