"""Shared pytest configuration. Fixtures live in tests/fixtures/ (one module per kind of data)."""

import os

# Offline guards: nothing in the suite may reach a hub or phone home.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("ANONYMIZED_TELEMETRY", "False")

pytest_plugins = [
    "tests.fixtures.worlds",
    "tests.fixtures.artifacts",
    "tests.fixtures.tiny_artifacts",
]
