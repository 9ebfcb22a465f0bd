"""D4RL's gym-mujoco v2 datasets through torchrl's ``D4RLExperienceReplay``, read as the reference
FQL reads them (``d4rl.qlearning_dataset``)."""
from __future__ import annotations

import functools
import http.client
import pathlib
import re
import warnings

import numpy as np
from tensordict import TensorDict

from torchrl_pql._compat import CheckedD4RLExperienceReplay, environment_restored
from torchrl_pql.data.common import DatasetError, OfflineDataset, one_line, to_unit_actions, transitions, validate_transitions
from torchrl_pql.extras import require

# D4RL's gym-mujoco environments and the Gymnasium environment each evaluates on (see load_d4rl).
D4RL_ENVS = {"halfcheetah": "HalfCheetah-v4", "hopper": "Hopper-v4", "walker2d": "Walker2d-v4"}
D4RL_LEVELS = ("random", "medium", "medium-replay", "medium-expert", "expert")
# D4RL's normalized-score references, (REF_MIN_SCORE, REF_MAX_SCORE) of d4rl/infos.py, the same for every level. Written
# here: D4RL itself needs gym < 0.25 and mujoco-py (MuJoCo 2.1's binaries, on no package index), so it is not a
# dependency, and neither torchrl nor Minari ships these numbers.
D4RL_REF_SCORES = {"halfcheetah": (-280.178953, 12135.0), "hopper": (-20.272305, 3234.3), "walker2d": (1.629008, 4592.3)}
D4RL_KEYS = ("observations", "actions", "rewards", "terminals", "timeouts")


def parse_d4rl_name(name: str) -> str:
    """The environment of a D4RL gym-mujoco v2 dataset name: ``hopper-medium-replay-v2`` -> ``hopper``."""
    match = re.fullmatch(r"(?P<env>[a-z0-9]+)-(?P<level>[a-z-]+)-v2", name)
    if match is None or match["env"] not in D4RL_ENVS or match["level"] not in D4RL_LEVELS:
        raise DatasetError(
            f"'d4rl:{name}' is not a D4RL gym-mujoco v2 dataset: use d4rl:<env>-<level>-v2 with env "
            f"{', '.join(D4RL_ENVS)} and level {', '.join(D4RL_LEVELS)}, such as 'd4rl:hopper-medium-replay-v2'"
        )
    return match["env"]


def make_d4rl_env(env: str, **kwargs):
    """Gymnasium's MuJoCo environment for a D4RL gym-mujoco dataset, 1000-step episodes (see :func:`load_d4rl`)."""
    import gymnasium

    with warnings.catch_warnings():  # -v4 is the version D4RL's data match, not an oversight
        warnings.filterwarnings("ignore", message=".*is out of date", category=DeprecationWarning)
        return gymnasium.make(D4RL_ENVS[env], max_episode_steps=1000, **kwargs)


def unflagged_ends(next_obs: np.ndarray, following: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Rows that end an episode without a terminal or timeout flag: their next observation is not the following row's
    observation (``following[i]``), though ``ends[i]`` is False. "Not" means more than 1e-6 apart in Euclidean norm,
    FQL's test in its ``get_dataset``."""
    return ~ends & (np.linalg.norm(next_obs.astype(np.float64) - following, axis=-1) > 1e-6)


def check_d4rl_file(raw: TensorDict, where: str, observation_shape: tuple, action_shape: tuple) -> None:
    """Checks a D4RL file's contents (TorchRL's TensorDict of it) before TorchRL reads them: its keys, their lengths,
    shapes and values (``next_observations`` too, when the file has it: it must have the observations' shape)."""
    missing = [key for key in D4RL_KEYS if key not in raw.keys()]
    if missing:
        raise DatasetError(f"{where}: missing key(s) {missing}; it has {sorted(raw.keys())}")
    arrays = {key: raw[key].numpy() for key in D4RL_KEYS + ("next_observations",) if key in raw.keys()}
    validate_transitions(arrays, where)
    n = len(arrays["observations"])
    shapes = {"observations": (n, *observation_shape), "next_observations": (n, *observation_shape), "actions": (n, *action_shape)}
    for key, value in arrays.items():
        if value.shape != shapes.get(key, (n,)):
            raise DatasetError(f"{where}: key {key!r} has shape {value.shape}, expected {shapes.get(key, (n,))}")


def load_d4rl(name: str, *, root: pathlib.Path, download: bool = True) -> OfflineDataset:
    """Loads a D4RL gym-mujoco v2 dataset with TorchRL's ``D4RLExperienceReplay`` (``direct_download=True``: D4RL's hdf5
    file from its URL, memory-mapped under ``<root>/<name>``), as the reference FQL reads it,
    ``d4rl.qlearning_dataset(env)`` with ``terminate_on_end=False``:

    - Rows whose ``timeouts`` flag is set are dropped: the step limit cut the episode there, so the row has no following
      observation (TorchRL keeps them, with ``("next", "truncated")`` set and the next observation zeroed).
    - The file's last row is dropped (TorchRL does; qlearning_dataset has no row after it).
    - The next observation: TorchRL takes the file's ``next_observations``, qlearning_dataset the following row's
      observation; they agree at every row inside an episode. A row with neither flag where they differ ends an episode
      unflagged (as at the join of medium-expert's two halves): qlearning_dataset would pair it with another episode's
      observation, so the file's next observation is kept, the row ends its episode, and the summary counts such rows.
      At a terminal row TorchRL's next observation is zeros where qlearning_dataset has the next episode's first one;
      the mask ``1 - terminals`` multiplies either away.
    - ``terminated`` is the file's ``terminals`` (mask ``1 - terminals``) and the reward the file's ``rewards``,
      unchanged; ``done`` is ``terminated`` (no timeout row is left).

    ``episode`` numbers the file's episodes (each ends at a terminal, timeout or unflagged end). Actions are mapped from
    the environment's bounds (already [-1, 1]) and clipped, as everywhere. :func:`check_d4rl_file` checks the file first.

    Evaluation runs on Gymnasium's ``HalfCheetah-v4``, ``Hopper-v4`` or ``Walker2d-v4`` with 1000-step episodes. D4RL's
    data and environments are gym's mujoco-py ones (its v2/v3 environments, which share model, reward and termination);
    Gymnasium's v4 is v3 on the ``mujoco`` bindings, while v5 changed models and rewards (Walker2d's right foot
    friction, Hopper's reward on the unhealthy step). Scores are normalized by D4RL's references, :data:`D4RL_REF_SCORES`.
    """
    require("minari", "d4rl: datasets")
    from torchrl.data.datasets.d4rl_infos import D4RL_DATASETS

    env_name = parse_d4rl_name(name)
    where, url, target = f"d4rl:{name}", D4RL_DATASETS[name], root / name
    env = make_d4rl_env(env_name)
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    shapes = env.observation_space.shape, env.action_space.shape
    env.close()
    if not download and not target.exists():
        raise DatasetError(f"{where}: {target} is missing and downloading is off")
    file = f"{where}: {url.rsplit('/', 1)[1]}"
    try:
        with environment_restored("D4RL_DATASET_DIR"):  # torchrl points it at its temporary download directory
            replay = CheckedD4RLExperienceReplay(
                name, check=lambda raw: check_d4rl_file(raw, file, *shapes),
                batch_size=1, direct_download=True, root=str(root), download=download,
            )
    except (http.client.HTTPException, OSError) as err:  # URLError is an OSError
        raise DatasetError(f"{where}: the download of {url} failed ({one_line(err)}); it would be saved as {target}") from err
    stored = replay[:]
    obs, next_obs = stored["observation"].numpy(), stored["next", "observation"].numpy()
    terminated = stored["next", "terminated"].numpy().reshape(-1)
    truncated = stored["next", "truncated"].numpy().reshape(-1)
    ends = terminated | truncated
    unflagged = np.append(unflagged_ends(next_obs[:-1], obs[1:], ends[:-1]), False)
    episode = np.concatenate([[0], np.cumsum((ends | unflagged)[:-1])])
    keep = ~truncated
    if not keep.any():
        raise DatasetError(f"{where}: {target}: every row is a timeout, no transition is left")
    try:
        action, clipped = to_unit_actions(stored["action"].numpy()[keep].astype(np.float64), low, high, file)
    except DatasetError as err:  # torchrl has stored the file by now: say where
        raise DatasetError(f"{err}; torchrl's copy of the file is {target}") from err
    reward = stored["next", "reward"].numpy()[keep]
    data = transitions(obs[keep], action, next_obs[keep], reward, terminated[keep], terminated[keep], episode[keep])
    return OfflineDataset(
        name=where,
        source=f"{target} (from {url})",
        data=data,
        make_env=functools.partial(make_d4rl_env, env_name),
        action_low=low,
        action_high=high,
        hub="d4rl",
        clipped_actions=clipped,
        ref_scores=D4RL_REF_SCORES[env_name],
        note=(f"{int(unflagged.sum()):,} rows end an episode with no terminal or timeout flag (the file's "
              "next_observations is not the following row's observation): kept with the file's next observation"
              if unflagged.any() else None),
    )
