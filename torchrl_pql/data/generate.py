"""Regenerates OGBench manipulation "play" datasets by OGBench's published procedure.

The procedure (OGBench's ``generate_manipspace`` script, which the ``ogbench`` package does not ship) is rebuilt here on
the package's own environments and scripted plan oracles:

- ``gymnasium.make(env, terminate_at_goal=False, mode="data_collection", max_episode_steps=1001)``;
- plan oracles (``noise=0.1, noise_smoothing=0.5``) picked by ``info["privileged/target_task"]``; actions clipped to [-1, 1];
- when the oracle is done, ``set_new_target(p_stack=...)`` gives the next task (``p_stack`` 0 for cube-single,
  U(0, 0.25) per episode for cube-double, 0.5 otherwise);
- per step: observation, action, terminal (episode end), ``prev_qpos``, ``prev_qvel``, ``prev_button_states`` (scene, puzzle);
- scene only: an episode whose block leaves the table region is redone;
- ``N`` training and ``max(N // 10, 1)`` validation episodes, saved with ``np.savez_compressed`` (float32, bool
  terminals, int64 button states).

Each episode is seeded from ``(seed, episode index)`` alone: a file depends on seed and episode count, not on ``workers``.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import pathlib
import random
from collections import defaultdict

import numpy as np

from torchrl_pql.data.ogbench import REGENERATED, validation_path
from torchrl_pql.extras import require
from torchrl_pql.options import GENERATED_EPISODES

ENVS = REGENERATED  # the environments whose play datasets this module makes
MAX_EPISODE_STEPS = 1001
DEFAULT_EPISODES = GENERATED_EPISODES

_worker_env = None
_worker_oracles = None


def dataset_filename(env: str, episodes: int = DEFAULT_EPISODES) -> str:
    """OGBench's file name for the official size; the size is appended otherwise."""
    return f"{env}-play-v0.npz" if episodes == DEFAULT_EPISODES else f"{env}-play-{episodes}ep-v0.npz"


def _make_env_and_oracles(env_name: str):
    require("ogbench", "torchrl-pql generate")
    import gymnasium
    import ogbench  # noqa: F401  (registers the environments)
    from ogbench.manipspace.oracles.plan.button_plan import ButtonPlanOracle
    from ogbench.manipspace.oracles.plan.cube_plan import CubePlanOracle
    from ogbench.manipspace.oracles.plan.drawer_plan import DrawerPlanOracle
    from ogbench.manipspace.oracles.plan.window_plan import WindowPlanOracle

    env = gymnasium.make(
        f"{env_name}-v0", terminate_at_goal=False, mode="data_collection", max_episode_steps=MAX_EPISODE_STEPS
    )
    kw = dict(env=env, noise=0.1, noise_smoothing=0.5)
    if env_name.startswith("cube"):
        oracles = {"cube": CubePlanOracle(**kw)}
    elif env_name == "scene":
        oracles = {
            "cube": CubePlanOracle(**kw),
            "button": ButtonPlanOracle(**kw),
            "drawer": DrawerPlanOracle(**kw),
            "window": WindowPlanOracle(**kw),
        }
    else:
        oracles = {"button": ButtonPlanOracle(gripper_always_closed=True, **kw)}
    return env, oracles


def _init_worker(env_name: str) -> None:
    import warnings

    # this process is the generator's own and draws nothing to a window: GLFW's notice of a missing DISPLAY, which
    # the CLI hides in its own process (cli.quiet_third_party), is not the user's to act on here either
    warnings.filterwarnings("ignore", message=".*DISPLAY environment variable is missing")
    global _worker_env, _worker_oracles
    _worker_env, _worker_oracles = _make_env_and_oracles(env_name)


def _scene_is_healthy(qpos: np.ndarray) -> bool:
    block = qpos[:, 14:17]
    if (block[:, 1] >= 0.29).any():
        return False
    off_left = (block[:, 1] <= -0.3) & ((block[:, 2] < 0.06) | (block[:, 2] > 0.08))
    return not off_left.any()


def _episode(args: tuple[str, int, int]) -> dict[str, np.ndarray]:
    env_name, seed, index = args
    env, oracles = _worker_env, _worker_oracles
    # The oracles' plan noise uses NumPy's global generator; the env its own.
    seed_seq = np.random.SeedSequence([seed, index])
    np.random.seed(seed_seq.generate_state(1)[0])
    env_seed = int(seed_seq.generate_state(2)[1])
    while True:
        ob, info = env.reset(seed=env_seed)
        env_seed = None  # a scene episode that is redone continues the environment's generator
        p_stack = np.random.uniform(0.0, 0.25) if env_name == "cube-double" else 0.0 if env_name == "cube-single" else 0.5
        agent = oracles[info["privileged/target_task"]]
        agent.reset(ob, info)
        episode = defaultdict(list)
        done = False
        while not done:
            action = np.clip(np.asarray(agent.select_action(ob, info)), -1, 1)
            next_ob, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
            if agent.done:
                agent_ob, agent_info = env.unwrapped.set_new_target(p_stack=p_stack)
                agent = oracles[agent_info["privileged/target_task"]]
                agent.reset(agent_ob, agent_info)
            episode["observations"].append(ob)
            episode["actions"].append(action)
            episode["terminals"].append(done)
            episode["qpos"].append(info["prev_qpos"])
            episode["qvel"].append(info["prev_qvel"])
            if "prev_button_states" in info:
                episode["button_states"].append(info["prev_button_states"])
            ob = next_ob
        arrays = {k: np.asarray(v) for k, v in episode.items()}
        if env_name != "scene" or _scene_is_healthy(arrays["qpos"]):
            return arrays


def _stack(episodes: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    dtypes = {"terminals": bool, "button_states": np.int64}
    return {
        key: np.concatenate([ep[key] for ep in episodes]).astype(dtypes.get(key, np.float32))
        for key in episodes[0]
    }


def _save_atomic(path: pathlib.Path, data: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **data)
    os.replace(tmp, path)


def generate_dataset(
    env: str,
    out_dir: str | os.PathLike,
    *,
    episodes: int = DEFAULT_EPISODES,
    seed: int = 0,
    workers: int | None = None,
    progress: bool = True,
    overwrite: bool = False,
) -> pathlib.Path:
    """Generates ``episodes`` training and ``max(episodes // 10, 1)`` validation episodes.

    Returns the training file's path (the validation file is its ``-val.npz``); an existing file is kept unless ``overwrite``.
    """
    if env not in ENVS:
        raise ValueError(f"generate: unknown environment {env!r}; choose one of {list(ENVS)}")
    if episodes < 1:
        raise ValueError(f"generate: episodes must be >= 1, got {episodes}")
    out_dir = pathlib.Path(out_dir).expanduser()
    out_dir.mkdir(parents=True, exist_ok=True)
    train_path = out_dir / dataset_filename(env, episodes)
    val_path = validation_path(train_path)
    if train_path.exists() and val_path.exists() and not overwrite:
        return train_path
    num_val = max(episodes // 10, 1)
    total = episodes + num_val
    workers = min(workers or os.cpu_count() or 1, total)
    tasks = [(env, seed, i) for i in range(total)]
    from tqdm.auto import tqdm

    bar = {"total": total, "desc": f"generate {env}", "unit": "ep", "disable": not progress}
    if workers == 1:  # here: OGBench's oracles draw from numpy's global generator, which comes back as it was
        numpy_state, python_state = np.random.get_state(), random.getstate()
        try:
            _init_worker(env)
            results = list(tqdm(map(_episode, tasks), **bar))
        finally:
            np.random.set_state(numpy_state)
            random.setstate(python_state)
    else:
        with mp.get_context("spawn").Pool(workers, initializer=_init_worker, initargs=(env,)) as pool:
            results = list(tqdm(pool.imap(_episode, tasks), **bar))
    _save_atomic(val_path, _stack(results[episodes:]))
    _save_atomic(train_path, _stack(results[:episodes]))
    return train_path
