"""Fixtures; helpers live in tests/helpers.py."""
import pytest
import torch

from helpers import ACT, OBS, make_batch
from torchrl_pql import make_pql_networks


@pytest.fixture
def batch():
    return make_batch()


@pytest.fixture
def networks():
    torch.manual_seed(0)
    return make_pql_networks(OBS, ACT, hidden_sizes=[32, 32])
