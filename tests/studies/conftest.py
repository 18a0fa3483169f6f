"""Shared fixtures of the study tests."""
import pytest
import torch


@pytest.fixture(autouse=True)
def _one_thread():
    """These small nets run far faster on one torch thread on a shared 2-core machine; restored after."""
    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(prev)
