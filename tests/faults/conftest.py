"""Model-side fault injection: torch single-threaded as in tests/model (its conftest's fixture)."""

from tests.model.conftest import _single_thread_torch  # noqa: F401 - autouse fixture, shared
