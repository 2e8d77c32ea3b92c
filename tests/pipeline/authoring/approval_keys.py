"""Approval keys for tests: ``SHIFT_KEYS_DIR`` always points at a fresh temporary directory
(never the real ``~/.config/shift/keys``). Imported by the authoring and rules conftests."""

from __future__ import annotations

import os

import pytest


@pytest.fixture(scope="session", autouse=True)
def _session_keys_dir(tmp_path_factory):
    """For session/module fixtures that run before the per-test one (no approvals there)."""
    old = os.environ.get("SHIFT_KEYS_DIR")
    os.environ["SHIFT_KEYS_DIR"] = str(tmp_path_factory.mktemp("session-keys"))
    yield
    if old is None:
        os.environ.pop("SHIFT_KEYS_DIR", None)
    else:
        os.environ["SHIFT_KEYS_DIR"] = old


@pytest.fixture(autouse=True)
def keys_dir(tmp_path_factory, monkeypatch):
    """A fresh, empty keys directory for each test (outside the test's tmp_path/workspace)."""
    d = tmp_path_factory.mktemp("keys")
    monkeypatch.setenv("SHIFT_KEYS_DIR", str(d))
    return d
