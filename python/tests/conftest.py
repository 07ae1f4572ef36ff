"""Fixtures shared by the Python tests."""

import pytest
import torch


@pytest.fixture
def one_thread():
    """torch on one thread for the test: a small forward pass is faster on one thread
    than on two contending on a busy machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
