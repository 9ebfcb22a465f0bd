"""Evaluation through TorchRL: the dataset's environment as a TorchRL env, the
one-step policy as a TensorDict module, episodes by ``env.rollout``."""
from __future__ import annotations

import gymnasium
import numpy as np
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.envs import DoubleToFloat, TransformedEnv
from torchrl.envs.libs.gym import GymWrapper
from torchrl.envs.gym_like import default_info_dict_reader

from torchrl_pql.data.datasets import OfflineDataset, denormalize_actions


class ActionToEnv(nn.Module):
    """Maps policy actions in [-1, 1] to the environment's bounds."""

    def __init__(self, low: np.ndarray, high: np.ndarray) -> None:
        super().__init__()
        self.register_buffer("low", torch.as_tensor(low, dtype=torch.float32))
        self.register_buffer("high", torch.as_tensor(high, dtype=torch.float32))

    def forward(self, action: torch.Tensor) -> torch.Tensor:
        return denormalize_actions(action, self.low, self.high)


class SuccessInfo(gymnasium.Wrapper):
    """Stores ``info["success"]`` (a Python bool in OGBench) as a NumPy array TorchRL can read."""

    def _fix(self, info):
        info["success"] = np.asarray(info.get("success", False), dtype=np.float32).reshape(1)
        return info

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return obs, self._fix(info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, self._fix(info)


def make_torchrl_env(dataset: OfflineDataset, *, seed: int | None = None):
    """The dataset's evaluation environment as a TorchRL env with float32
    observations, and its episode step limit."""
    gym_env = dataset.make_env()
    max_steps = gym_env.spec.max_episode_steps if gym_env.spec is not None else None
    if dataset.kind == "ogbench":
        gym_env = SuccessInfo(gym_env)
    env = GymWrapper(gym_env, device="cpu")
    if dataset.kind == "ogbench":
        env.set_info_dict_reader(default_info_dict_reader(["success"]))
    env = TransformedEnv(env, DoubleToFloat())
    if seed is not None:
        env.set_seed(seed)
    return env, max_steps or 1000


def make_eval_policy(actor_network, dataset: OfflineDataset) -> TensorDictSequential:
    """One-step policy (fresh N(0, I) noise per step, as FQL evaluates) in env units."""
    to_env = TensorDictModule(
        ActionToEnv(dataset.action_low, dataset.action_high), in_keys=["action"], out_keys=["action"]
    )
    return TensorDictSequential(actor_network, to_env)


@torch.no_grad()
def evaluate(actor_network, dataset: OfflineDataset, *, episodes: int, seed: int = 0) -> dict[str, float]:
    """Runs ``episodes`` episodes; returns the mean return, and the OGBench
    success rate (%) or the D4RL normalised score where the dataset has one."""
    env, max_steps = make_torchrl_env(dataset, seed=seed)
    policy = make_eval_policy(actor_network, dataset)
    returns, successes, lengths = [], [], []
    for _ in range(episodes):
        rollout = env.rollout(max_steps, policy, break_when_any_done=True)
        returns.append(rollout["next", "reward"].sum().item())
        lengths.append(rollout.shape[0])
        if ("next", "success") in rollout.keys(True):
            successes.append(float(rollout["next", "success"][-1].item()))
    env.close()
    result = {"return": float(np.mean(returns)), "episode_length": float(np.mean(lengths))}
    if successes:
        result["success"] = 100.0 * float(np.mean(successes))
    if dataset.ref_scores is not None:
        low, high = dataset.ref_scores
        result["normalized_score"] = 100.0 * (result["return"] - low) / (high - low)
    return result
