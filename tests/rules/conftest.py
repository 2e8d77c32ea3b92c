"""Rule tests never touch the real approval keys: a temporary SHIFT_KEYS_DIR per test."""

from tests.pipeline.authoring.approval_keys import _session_keys_dir, keys_dir  # noqa: F401
