"""Errors of the artifact reader (kept apart so that every ``model.data`` module can raise them)."""

from __future__ import annotations

__all__ = ["ArtifactError", "ArtifactSchemaError", "ArtifactInvalid", "FIX"]

#: The fix for a directory that is missing, incomplete or of another schema version.
FIX = "re-run `shift-label build`"


class ArtifactError(RuntimeError):
    """An artifact directory that cannot be read (the message names the file and the fix)."""


class ArtifactSchemaError(ArtifactError):
    """The directory was written with another artifact schema version."""


class ArtifactInvalid(ArtifactError):
    """A file of the directory breaks the contract of ARTIFACTS.md (schema, uniqueness, lengths,
    K, raster shards); the message is one line: the file, what is wrong, the fix."""
