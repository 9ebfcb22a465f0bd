"""Evaluation through torchrl's :class:`~torchrl.collectors.Evaluator`: the dataset's environment as a TorchRL env, the
one-step policy with fresh N(0, I) noise per step (as FQL evaluates), episodes collected by the Evaluator's collector."""
from __future__ import annotations

import copy
import functools

from torchrl_pql.extras import require

require("train", "torchrl_pql.evaluate")

import gymnasium
import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Evaluator
from torchrl.data import Unbounded
from torchrl.envs import ActionScaling, CatTensors, Compose, DoubleToFloat, TransformedEnv
from torchrl.envs.gym_like import default_info_dict_reader
from torchrl.envs.libs.gym import GymWrapper
from torchrl.modules import OneStepPolicy

from torchrl_pql.data import OfflineDataset


class EvalPolicy(TensorDictModuleBase):
    """The one-step policy for evaluation: fresh N(0, I) noise per step, actions in [-1, 1] (see :func:`action_scaling`).

    It holds a copy of a :class:`~torchrl.modules.OneStepPolicy`'s ``module`` under the same name, so the training
    actor's weights (``TensorDict.from_module``) load into it by name. Its noise comes from a generator of its own, so
    evaluation (in the training thread or the Evaluator's) leaves the global torch RNG, and exact resume, untouched.
    """

    def __init__(self, actor_network: OneStepPolicy, *, seed: int = 0) -> None:
        super().__init__()
        if not isinstance(actor_network, OneStepPolicy):
            raise TypeError(f"evaluation needs a torchrl OneStepPolicy actor, got {type(actor_network).__name__}")
        self.module = copy.deepcopy(actor_network.module)
        self.in_keys, self.out_keys = list(actor_network.in_keys[:1]), list(actor_network.out_keys)
        self.generator = torch.Generator().manual_seed(seed)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        observation = tensordict.get(self.in_keys[0])
        noise = torch.randn(*observation.shape[:-1], self.module.action_dim, generator=self.generator)
        tensordict.set(self.out_keys[0], self.module(observation, noise.to(observation.device)))
        return tensordict


def action_scaling(low, high) -> ActionScaling:
    """torchrl's ``ActionScaling`` from the dataset's action bounds: the policy acts in [-1, 1], the environment
    receives ``low + (a + 1) (high - low) / 2`` (the inverse of the data's mapping)."""
    low, high = torch.as_tensor(low, dtype=torch.float32), torch.as_tensor(high, dtype=torch.float32)
    return ActionScaling(loc=(high + low) / 2, scale=(high - low) / 2)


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


class EpisodeEnd(gymnasium.Wrapper):
    """Calls ``callback()`` when an episode ends (terminated or truncated): ``torchrl-pql eval``'s
    progress bar. Written here because torchrl's ``Evaluator`` reports nothing until it is done."""

    def __init__(self, env, callback) -> None:
        super().__init__(env)
        self.callback = callback

    def step(self, action):
        out = self.env.step(action)
        if out[2] or out[3]:
            self.callback()
        return out


def make_torchrl_env(dataset: OfflineDataset, *, seed: int | None = None, wrappers=(), **make_kwargs):
    """The dataset's evaluation environment as a TorchRL env with float32 observations and actions in [-1, 1]
    (:func:`action_scaling`), and its episode step limit. A dict observation is concatenated into ``observation`` in the
    dataset's order (``dataset.observation_keys``). ``wrappers`` (gymnasium wrapper classes or factories) wrap the
    gymnasium env in turn; ``make_kwargs`` go to ``gymnasium.make`` (``render_mode``, ``width``, ...)."""
    gym_env = dataset.make_env(**make_kwargs)
    max_steps = gym_env.spec.max_episode_steps if gym_env.spec is not None else None
    if dataset.hub == "ogbench":
        gym_env = SuccessInfo(gym_env)
    for wrapper in wrappers:
        gym_env = wrapper(gym_env)
    env = GymWrapper(gym_env, device="cpu")
    if dataset.hub == "ogbench":
        # the spec given, not inferred: torchrl infers shape () for this (1,) entry, and the collector's preallocated
        # rollout then resizes it on every evaluation (deprecated in torch)
        success_spec = {"success": Unbounded(shape=(1,), dtype=torch.float32)}
        env.set_info_dict_reader(default_info_dict_reader(["success"], spec=success_spec))
    transforms = [DoubleToFloat(), action_scaling(dataset.action_low, dataset.action_high)]
    if dataset.observation_keys is not None:
        keys = [key[0] if len(key) == 1 else key for key in dataset.observation_keys]
        transforms.append(CatTensors(in_keys=keys, out_key="observation", del_keys=True, sort=False))
    env = TransformedEnv(env, Compose(*transforms))
    if seed is not None:
        env.set_seed(seed)
    return env, max_steps or 1000


def start_as_the_evaluator(env, policy: EvalPolicy) -> None:
    """Leaves a freshly seeded ``env`` and ``policy`` where torchrl 0.15's Evaluator starts its first episode (it resets
    its env once more and draws the policy's noise once before it): ``env.rollout(max_steps, policy)`` then plays it."""
    env.reset()
    torch.randn(policy.module.action_dim, generator=policy.generator)


def _success(trajectories: TensorDictBase) -> dict[str, float]:
    """OGBench success (%): the success flag at each episode's last step."""
    if ("next", "success") not in trajectories.keys(True):
        return {}
    mask = trajectories.get(("collector", "mask"))
    last = mask.reshape(mask.shape[0], -1).sum(-1) - 1
    flags = trajectories.get(("next", "success")).reshape(mask.shape[0], mask.shape[1])
    return {"success": 100.0 * flags[torch.arange(mask.shape[0]), last].float().mean().item()}


def make_evaluator(dataset: OfflineDataset, actor_network, *, episodes: int, seed: int = 0, on_episode_end=None,
                   max_steps: int | None = None) -> Evaluator:
    """A torchrl Evaluator of the one-step policy on the dataset's environment.

    It holds its own copy of the policy; :meth:`Evaluator.evaluate` and :meth:`~Evaluator.trigger_eval` load the weights
    they are given into it. Metrics: ``eval/reward`` (mean return), ``eval/episode_length``, and ``eval/success``
    (OGBench, %) or ``eval/normalized_score`` (D4RL reference returns), see :func:`scores`. ``max_steps``: the episode
    step limit, read from an environment built for it if not given.
    """
    if max_steps is None:
        env, max_steps = make_torchrl_env(dataset)  # the step limit, from the env spec
        env.close()
    return Evaluator(
        lambda: make_torchrl_env(dataset, seed=seed,
                                 wrappers=[functools.partial(EpisodeEnd, callback=on_episode_end)] if on_episode_end else ())[0],
        policy_factory=lambda env: EvalPolicy(actor_network, seed=seed),
        num_trajectories=episodes,
        max_steps=max_steps,
        metrics_fn=_success,
        # the policy needs no env transform; "padded" is the layout _success reads (torchrl 0.16 changes the default)
        collector_kwargs={"auto_register_policy_transforms": False, "traj_format": "padded"},
        backend="thread",
        busy_policy="skip",
    )


def scores(result: dict, dataset: OfflineDataset) -> dict[str, float]:
    """An Evaluator result as the numbers we report: return, episode length, and success (%) or the D4RL normalised
    score (100 = expert reference) where they exist."""
    out = {"return": float(result["eval/reward"]), "episode_length": float(result["eval/episode_length"])}
    if "eval/success" in result:
        out["success"] = float(result["eval/success"])
    if dataset.ref_scores is not None:
        low, high = dataset.ref_scores
        out["normalized_score"] = 100.0 * (out["return"] - low) / (high - low)
    return out


def evaluate(actor_network, dataset: OfflineDataset, *, episodes: int, seed: int = 0, progress: bool = False) -> dict[str, float]:
    """Blocking evaluation of ``episodes`` episodes (what ``torchrl-pql eval`` runs), with a progress bar if ``progress``."""
    from tqdm.auto import tqdm

    with tqdm(total=episodes, desc="eval", unit="ep", disable=not progress, dynamic_ncols=True) as bar:
        evaluator = make_evaluator(dataset, actor_network, episodes=episodes, seed=seed,
                                   on_episode_end=lambda: bar.update(1) if bar.n < episodes else None)
        try:
            return scores(evaluator.evaluate(Evaluator.extract_weights(actor_network)), dataset)
        finally:
            evaluator.shutdown()
