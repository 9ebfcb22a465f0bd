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

    from torchrl_pql.data import OfflineDataset

    td = make_batch(batch=n, obs=obs, act=act, seed=seed)
    td["episode"] = torch.arange(n) // 64
    if reward is not None:
        td["next", "reward"].fill_(reward)

    def no_env():
        raise RuntimeError("synthetic dataset has no environment")

    return OfflineDataset(
        name="synthetic", source="memory", data=td, make_env=no_env,
        action_low=-np.ones(act), action_high=np.ones(act), hub="synthetic",
    )


import contextlib
import os


@contextlib.contextmanager
def minari_datasets_path(path):
    """``MINARI_DATASETS_PATH`` set to ``path`` inside the block only (Minari reads the variable)."""
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous


def create_minari_dataset(datasets_path, dataset_id, *, episodes, steps, **create_kwargs):
    """A Minari dataset of uniform-random Pendulum episodes (action bounds [-2, 2]),
    made with minari.DataCollector in ``datasets_path`` (MINARI_DATASETS_PATH while it is made)."""
    import gymnasium as gym
    import minari
    import numpy as np

    with minari_datasets_path(datasets_path):
        env = minari.DataCollector(gym.make("Pendulum-v1", max_episode_steps=steps))
        rng = np.random.default_rng(0)
        for episode in range(episodes):
            env.reset(seed=episode)
            for _ in range(steps):
                *_, terminated, truncated, _ = env.step(rng.uniform(-2, 2, size=1).astype(np.float32))
                if terminated or truncated:
                    break
        return env.create_dataset(dataset_id=dataset_id, algorithm_name="uniform random", **create_kwargs)


def write_random_ogbench_locomotion(path, env_id, *, episodes, steps, seed=0):
    """An OGBench-format file of uniform-random episodes on a locomotion environment
    (e.g. ``antmaze-large-v0``), laid out as OGBench's files are: per row the
    observation, the action taken from it, ``qpos``/``qvel`` of that state (the
    step's ``info["prev_qpos"]``), and ``terminals`` at each episode's last row."""
    import gymnasium
    import numpy as np
    import ogbench  # noqa: F401  (registers the environments)

    env = gymnasium.make(env_id, terminate_at_goal=False, max_episode_steps=steps)
    rng = np.random.default_rng(seed)
    rows = {k: [] for k in ("observations", "actions", "terminals", "qpos", "qvel")}
    for episode in range(episodes):
        ob, _ = env.reset(seed=seed * 1000 + episode)
        for t in range(steps):
            action = rng.uniform(-1, 1, size=env.action_space.shape).astype(np.float32)
            next_ob, _, _, _, info = env.step(action)
            for key, value in (("observations", ob), ("actions", action), ("terminals", t == steps - 1),
                               ("qpos", info["prev_qpos"]), ("qvel", info["prev_qvel"])):
                rows[key].append(value)
            ob = next_ob
    env.close()
    arrays = {k: np.asarray(v, dtype=bool if k == "terminals" else np.float32) for k, v in rows.items()}
    np.savez_compressed(path, **arrays)
    return arrays


def create_minari_env_dataset(datasets_path, dataset_id, env_id, *, episodes, steps, seed=0):
    """A Minari dataset of uniform-random episodes on a real environment (Hopper,
    AdroitHandPen, AntMaze, FrankaKitchen), made with minari.DataCollector in ``datasets_path``."""
    import gymnasium as gym
    import minari

    from torchrl_pql._compat import import_gymnasium_robotics

    import_gymnasium_robotics()  # registers Adroit, AntMaze and Kitchen

    with minari_datasets_path(datasets_path):
        env = minari.DataCollector(gym.make(env_id, max_episode_steps=steps))
        env.action_space.seed(seed)
        for episode in range(episodes):
            env.reset(seed=seed * 1000 + episode)
            while True:
                *_, terminated, truncated, _ = env.step(env.action_space.sample())
                if terminated or truncated:
                    break
        return env.create_dataset(dataset_id=dataset_id, algorithm_name="uniform random")


def write_random_d4rl_locomotion(path, env_id="Hopper-v4", *, steps=(40, 12, 15, 6), seed=0):
    """A D4RL-format (v2 gym-mujoco) hdf5 file of uniform-random episodes on ``env_id``,
    laid out as D4RL's files are: per row the observation, the action taken from it, the
    step's reward, ``terminals`` (the step terminated), ``timeouts`` (the step hit the
    episode's step limit), ``next_observations``, ``infos/qpos``/``infos/qvel`` of the
    observed state, and ``metadata/...``. Episode ``k`` runs at most ``steps[k]`` steps; one
    that reaches it without terminating gets a timeout, except the last, which is cut off
    without a flag (as a replay buffer's end is). Returns the arrays written."""
    import gymnasium
    import h5py
    import numpy as np

    env = gymnasium.make(env_id)
    rng = np.random.default_rng(seed)
    keys = ("observations", "actions", "rewards", "terminals", "timeouts", "next_observations", "infos/qpos", "infos/qvel")
    rows = {key: [] for key in keys}
    for episode, limit in enumerate(steps):
        ob, _ = env.reset(seed=seed * 1000 + episode)
        for t in range(limit):
            qpos, qvel = env.unwrapped.data.qpos.copy(), env.unwrapped.data.qvel.copy()
            action = rng.uniform(-1, 1, size=env.action_space.shape).astype(np.float32)
            next_ob, reward, terminated, _, _ = env.step(action)
            timeout = not terminated and t == limit - 1 and episode < len(steps) - 1
            for key, value in zip(keys, (ob, action, reward, terminated, timeout, next_ob, qpos, qvel)):
                rows[key].append(value)
            ob = next_ob
            if terminated:
                break
    env.close()
    arrays = {key: np.asarray(value, dtype=bool if key in ("terminals", "timeouts") else np.float32) for key, value in rows.items()}
    with h5py.File(path, "w") as file:
        for key, value in arrays.items():
            file.create_dataset(key, data=value)
        file["metadata/algorithm"] = "uniform random"
        file["metadata/iteration"] = np.int64(0)
        file["metadata/policy/fc0/weight"] = np.zeros((4, 11), np.float32)
    return arrays
