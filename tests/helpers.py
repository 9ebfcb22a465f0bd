"""Test helpers: batches, datasets without an environment, a local Minari dataset, the committed
data fixtures (tests/fixtures/data: ``python tests/helpers.py`` remakes them)."""
import contextlib
import os
import pathlib
import shutil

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
    step's ``info["prev_qpos"]``), and ``terminals`` at each episode's last row. Seeded by
    ``seed`` alone: OGBench's reset draws the task and the start's noise from numpy's global
    generator, which is seeded here and restored after."""
    import gymnasium
    import numpy as np
    import ogbench  # noqa: F401  (registers the environments)

    env = gymnasium.make(env_id, terminate_at_goal=False, max_episode_steps=steps)
    rng, state = np.random.default_rng(seed), np.random.get_state()
    np.random.seed(seed)
    rows = {k: [] for k in ("observations", "actions", "terminals", "qpos", "qvel")}
    try:
        for episode in range(episodes):
            ob, _ = env.reset(seed=seed * 1000 + episode)
            for t in range(steps):
                action = rng.uniform(-1, 1, size=env.action_space.shape).astype(np.float32)
                next_ob, _, _, _, info = env.step(action)
                for key, value in (("observations", ob), ("actions", action), ("terminals", t == steps - 1),
                                   ("qpos", info["prev_qpos"]), ("qvel", info["prev_qvel"])):
                    rows[key].append(value)
                ob = next_ob
    finally:
        np.random.set_state(state)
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


# ----------------------------------------------------------------------------- committed data fixtures

FIXTURES = pathlib.Path(__file__).resolve().parent / "fixtures" / "data"
CUBE = "ogbench/cube-single-play-2ep-v0.npz"  # its -val.npz beside it
CUBE_ROWS = 51  # rows kept of each episode: 50 transitions (OGBench drops each episode's last observation)
# family -> (dataset id, environment): 3 uniform-random episodes of 25 steps each
MINARI_FIXTURES = {
    "hopper": ("pqltest/hopper/random-v0", "Hopper-v5"),
    "pen": ("pqltest/pen/random-v0", "AdroitHandPen-v1"),
    "antmaze": ("pqltest/antmaze/random-v0", "AntMaze_UMaze-v5"),
    "kitchen": ("pqltest/kitchen/random-v0", "FrankaKitchen-v1"),
}


def copy_fixtures(tmp_path_factory, *paths):
    """A fresh copy of the committed fixture files ``paths`` (relative to FIXTURES), so that no
    test changes them; returns the copy's root."""
    root = tmp_path_factory.mktemp("fixtures")
    for path in paths:
        (root / path).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(FIXTURES / path, root / path)
    return root


def first_rows_of_each_episode(arrays, rows):
    """An OGBench-format file's arrays cut to the first ``rows`` rows of each episode, each
    kept episode ending with a terminal at its last row."""
    import numpy as np

    starts = np.concatenate([[0], np.nonzero(arrays["terminals"])[0][:-1] + 1])
    keep = (starts[:, None] + np.arange(rows)).reshape(-1)
    cut = {key: value[keep] for key, value in arrays.items()}
    cut["terminals"] = np.arange(len(keep)) % rows == rows - 1
    return cut


def rewrite_hdf5_compressed(path):
    """The HDF5 file at ``path`` rewritten with the same groups, datasets and attributes, each
    dataset one gzip-compressed chunk (minari.DataCollector's chunked datasets take a few KB of
    index each: a Kitchen dataset of 75 steps would be 240 KB)."""
    import h5py

    tmp = path.with_name(path.name + ".tmp")
    with h5py.File(path) as src, h5py.File(tmp, "w", libver="latest") as dst:
        dst.attrs.update(src.attrs)

        def copy(name, obj):
            if isinstance(obj, h5py.Dataset):
                packed = dict(chunks=obj.shape, compression="gzip", shuffle=True) if obj.size > 1 else {}
                new = dst.create_dataset(name, data=obj[()], **packed)
            else:
                new = dst.require_group(name)
            new.attrs.update(obj.attrs)

        src.visititems(copy)
    tmp.replace(path)


def read_hdf5(path):
    """Every dataset of an HDF5 file by its path, and every attribute as ``path@name``."""
    import h5py

    arrays = {}

    def read(name, obj):
        if isinstance(obj, h5py.Dataset):
            arrays[name] = obj[()]
        arrays.update({f"{name}@{key}": value for key, value in obj.attrs.items()})

    with h5py.File(path) as file:
        read("", file)
        file.visititems(read)
    return arrays


def write_fixtures(root=FIXTURES):
    """(Re)makes every file of tests/fixtures/data under ``root``, by the real procedures:
    OGBench's cube-single play procedure (generate_dataset: 2 episodes, seed 0, and its 1-episode
    -val.npz), cut to the first CUBE_ROWS rows of each episode; random-action antmaze-large
    episodes in OGBench's layout (2 x 30 steps, the -val.npz 1 x 30); random-action Hopper-v4
    episodes in D4RL's layout; and a Minari dataset per MINARI_FIXTURES family (minari.DataCollector,
    repacked by rewrite_hdf5_compressed). Deterministic: the same arrays on every run."""
    import tempfile

    import numpy as np

    from torchrl_pql.data.generate import generate_dataset

    root = pathlib.Path(root)
    ogbench = root / "ogbench"
    ogbench.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as scratch:
        made = generate_dataset("cube-single", scratch, episodes=2, seed=0, workers=1, progress=False)
        for suffix in ("", "-val"):
            with np.load(made.with_name(made.stem + suffix + ".npz")) as file:
                cut = first_rows_of_each_episode(dict(file), CUBE_ROWS)
            np.savez_compressed(root / CUBE.replace(".npz", suffix + ".npz"), **cut)
    write_random_ogbench_locomotion(ogbench / "antmaze-large-navigate-v0.npz", "antmaze-large-v0", episodes=2, steps=30)
    write_random_ogbench_locomotion(ogbench / "antmaze-large-navigate-v0-val.npz", "antmaze-large-v0", episodes=1, steps=30, seed=1)
    (root / "d4rl").mkdir(exist_ok=True)
    write_random_d4rl_locomotion(root / "d4rl" / "hopper_medium_replay-v2.hdf5")
    for dataset_id, env_id in MINARI_FIXTURES.values():
        shutil.rmtree(root / "minari" / dataset_id, ignore_errors=True)
        create_minari_env_dataset(root / "minari", dataset_id, env_id, episodes=3, steps=25)
        rewrite_hdf5_compressed(root / "minari" / dataset_id / "data" / "main_data.hdf5")


if __name__ == "__main__":
    write_fixtures()
