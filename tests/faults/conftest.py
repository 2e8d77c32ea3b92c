"""Model-side fault injection: torch single-threaded as in tests/model (see its conftest)."""

import pytest
import torch


@pytest.fixture(autouse=True)
def _single_thread_torch():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
