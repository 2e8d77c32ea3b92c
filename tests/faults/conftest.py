"""Model-side fault injection: torch single-threaded as in tests/model (its conftest's fixture),
and one tiny artifacts directory per test module (``art``: modules damage their own copy)."""

from pathlib import Path

import pytest

from tests.fixtures.tiny_artifacts import write_tiny_artifacts
from tests.model.conftest import _single_thread_torch  # noqa: F401 - autouse fixture, shared


@pytest.fixture(scope="module")
def art(request, tmp_path_factory) -> Path:
    return write_tiny_artifacts(tmp_path_factory.mktemp(request.module.__name__.rsplit(".", 1)[-1]) / "ds", n=30)
