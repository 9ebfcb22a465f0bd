"""Test helpers: batches, datasets without an environment, a local Minari dataset."""
import torch
from tensordict import TensorDict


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


def create_minari_dataset(datasets_path, dataset_id, *, episodes, steps, **create_kwargs):
    """A Minari dataset of uniform-random Pendulum episodes (action bounds [-2, 2]),
    made with minari.DataCollector in ``datasets_path`` (set as MINARI_DATASETS_PATH)."""
    import os

    import gymnasium as gym
    import minari
    import numpy as np

    os.environ["MINARI_DATASETS_PATH"] = str(datasets_path)
    env = minari.DataCollector(gym.make("Pendulum-v1", max_episode_steps=steps))
    rng = np.random.default_rng(0)
    for episode in range(episodes):
        env.reset(seed=episode)
        for _ in range(steps):
            *_, terminated, truncated, _ = env.step(rng.uniform(-2, 2, size=1).astype(np.float32))
            if terminated or truncated:
                break
    return env.create_dataset(dataset_id=dataset_id, algorithm_name="uniform random", **create_kwargs)
