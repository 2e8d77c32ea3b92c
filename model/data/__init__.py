"""Reading the artifacts of ``shift-label build`` (ARTIFACTS.md) into typed batches.

    from model.data import ArtifactDataset, make_loader
"""

from model.data.dataset import (
    ArtifactDataset,
    ArtifactError,
    ArtifactInvalid,
    ArtifactSchemaError,
    make_loader,
    read_manifest,
    resolve_rules,
)
from model.data.schema import ARTIFACT_SCHEMA_VERSION
from model.data.validate import validate_artifacts

__all__ = [
    "ARTIFACT_SCHEMA_VERSION", "ArtifactDataset", "ArtifactError", "ArtifactInvalid", "ArtifactSchemaError",
    "make_loader", "read_manifest", "resolve_rules", "validate_artifacts",
]
