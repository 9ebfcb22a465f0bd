import pytest
import torch
from tensordict import TensorDict

from torchrl_pql import make_pql_networks

OBS, ACT, BATCH = 7, 3, 16


def make_batch(batch=BATCH, obs=OBS, act=ACT, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": torch.randn(batch, obs, generator=g),
            "action": torch.rand(batch, act, generator=g) * 2 - 1,
            "next": {
                "observation": torch.randn(batch, obs, generator=g),
                "reward": torch.randn(batch, 1, generator=g),
                "done": torch.zeros(batch, 1, dtype=torch.bool),
                "terminated": torch.zeros(batch, 1, dtype=torch.bool),
            },
        },
        [batch],
    )


@pytest.fixture
def batch():
    return make_batch()


@pytest.fixture
def networks():
    torch.manual_seed(0)
    return make_pql_networks(OBS, ACT, hidden_sizes=[32, 32])


def synthetic_dataset(n=512, obs=OBS, act=ACT, seed=0, reward=None):
    """An OfflineDataset of random transitions with no environment (for training-loop tests)."""
    import numpy as np

    from torchrl_pql.data.datasets import OfflineDataset

    td = make_batch(batch=n, obs=obs, act=act, seed=seed)
    td["episode"] = torch.arange(n) // 64
    if reward is not None:
        td["next", "reward"].fill_(reward)

    def no_env():
        raise RuntimeError("synthetic dataset has no environment")

    return OfflineDataset(
        name="synthetic", source="memory", data=td, make_env=no_env,
        action_low=-np.ones(act), action_high=np.ones(act), kind="synthetic",
    )
