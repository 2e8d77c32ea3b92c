"""Model tests run torch single-threaded: the tiny tensors here gain nothing from threads, and on
a shared 2-core machine an OpenMP barrier waits ~40 ms per op when the other core is busy
(measured: conv2d on a [10, 3, 16, 16] batch, 0.4 ms with 1 thread vs 38 ms with 2 under load).
Scoped to tests under tests/model/ and restored afterwards."""

import pytest
import torch


@pytest.fixture(autouse=True)
def _single_thread_torch():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
