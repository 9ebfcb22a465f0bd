"""Offline datasets as TorchRL replay buffers: OGBench and Minari (the D4RL family).

A dataset is addressed by a string:

- ``ogbench:<name>``: an OGBench single-task dataset such as
  ``cube-single-play-singletask-task2-v0``, read from ``<data_dir>/ogbench``
  (no download: make it with ``torchrl-pql generate``). Names without
  ``-taskN`` use OGBench's default task.
- ``minari:<id>``: any Minari dataset id (``mujoco/hopper/medium-v0``,
  ``D4RL/pen/human-v2``), downloaded by Minari for users with a network or
  read from the local Minari cache.
- a path to an OGBench-format ``.npz`` file whose name starts with the
  environment (``cube-single-play-200ep-v0.npz``); ``task`` picks the task.

Every dataset becomes one flat TensorDict of transitions with TorchRL's keys
``observation``, ``action``, ``("next", "observation" | "reward" | "done" |
"terminated")`` and ``episode``, rewards float32 of shape ``[N, 1]``, actions
mapped to [-1, 1] from the action space's bounds and clipped to
``[-1 + 1e-5, 1 - 1e-5]`` as FQL does (the count is reported).
"""
from __future__ import annotations

import dataclasses
import os
import pathlib
import re
import zipfile
from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.datasets import BaseDatasetExperienceReplay
from torchrl.data.replay_buffers import RandomSampler

from torchrl_pql.data.generate import ENVS

ACTION_CLIP = 1 - 1e-5
DATA_DIR_ENV = "TORCHRL_PQL_DATA"
# OGBench's default evaluation task of each manipulation environment.
DEFAULT_TASKS = {"cube-single": 2, "cube-double": 2, "scene": 2, "puzzle-3x3": 4, "puzzle-4x4": 4}
OGBENCH_KEYS = ("observations", "actions", "terminals", "qpos", "qvel")


class DatasetError(ValueError):
    """A dataset that cannot be trained on; the message names the file, key or rows."""


def default_data_dir() -> pathlib.Path:
    """``$TORCHRL_PQL_DATA``, else ``$XDG_CACHE_HOME/torchrl_pql`` (``~/.cache/torchrl_pql``)."""
    if os.environ.get(DATA_DIR_ENV):
        return pathlib.Path(os.environ[DATA_DIR_ENV]).expanduser()
    cache = os.environ.get("XDG_CACHE_HOME") or "~/.cache"
    return pathlib.Path(cache).expanduser() / "torchrl_pql"


@dataclasses.dataclass
class OfflineDataset:
    """Transitions plus what evaluation needs: how to make the environment and score it."""

    name: str
    source: str
    data: TensorDict
    make_env: Callable[[], object]
    action_low: np.ndarray
    action_high: np.ndarray
    kind: str  # "ogbench" or "minari"
    clipped_actions: int = 0
    ref_scores: tuple[float, float] | None = None  # D4RL (min, max) reference returns

    @property
    def observation_dim(self) -> int:
        return self.data["observation"].shape[-1]

    @property
    def action_dim(self) -> int:
        return self.data["action"].shape[-1]

    def summary(self) -> str:
        reward = self.data["next", "reward"]
        lines = [
            f"dataset      {self.name}",
            f"source       {self.source}",
            f"transitions  {self.data.shape[0]:,}",
            f"episodes     {int(self.data['episode'].unique().numel()):,}",
            f"observation  {self.observation_dim}",
            f"action       {self.action_dim} (bounds mapped to [-1, 1]; "
            f"{self.clipped_actions:,} coordinates clipped to +-{ACTION_CLIP})",
            f"reward       [{reward.min().item():.4g}, {reward.max().item():.4g}], mean {reward.mean().item():.4g}",
            f"terminated   {int(self.data['next', 'terminated'].sum()):,} transitions",
        ]
        return "\n".join(lines)

    def replay_buffer(self, batch_size: int, *, device: str | torch.device = "cpu") -> TensorDictReplayBuffer:
        """A TorchRL replay buffer over all transitions, sampled uniformly with replacement."""
        buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(self.data.shape[0], device=device),
            sampler=RandomSampler(),
            batch_size=batch_size,
        )
        buffer.extend(self.data)
        return buffer


def normalize_actions(action: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """Maps actions from ``[low, high]`` to [-1, 1]."""
    return 2 * (action - low) / (high - low) - 1


def denormalize_actions(action, low, high):
    """Maps policy actions from [-1, 1] back to ``[low, high]``."""
    return low + (action + 1) * (high - low) / 2


def validate_transitions(arrays: dict[str, np.ndarray], where: str) -> None:
    """Stops on empty data, mismatched lengths and non-finite values, naming key and rows."""
    lengths = {key: len(value) for key, value in arrays.items()}
    if not lengths or max(lengths.values()) == 0:
        raise DatasetError(f"{where}: the dataset is empty")
    if len(set(lengths.values())) > 1:
        raise DatasetError(f"{where}: keys have mismatched lengths {lengths}")
    for key, value in arrays.items():
        if np.issubdtype(value.dtype, np.floating):
            bad = ~np.isfinite(value)
            if bad.any():
                rows = np.unique(np.nonzero(bad)[0])
                raise DatasetError(
                    f"{where}: key {key!r} has {int(bad.sum())} non-finite values (NaN or inf) "
                    f"in rows {rows[:10].tolist()}{' ...' if len(rows) > 10 else ''}"
                )


def _to_unit_actions(action: np.ndarray, low: np.ndarray, high: np.ndarray, where: str) -> tuple[np.ndarray, int]:
    outside = (action < low) | (action > high)
    if outside.any():
        rows = np.unique(np.nonzero(outside)[0])
        raise DatasetError(
            f"{where}: key 'actions' has {int(outside.sum())} values outside the action space "
            f"[{low.min():.4g}, {high.max():.4g}], in rows {rows[:10].tolist()}"
            f"{' ...' if len(rows) > 10 else ''}; e.g. {action[rows[0]].tolist()}"
        )
    unit = normalize_actions(action.astype(np.float64), low, high)
    clipped = int((np.abs(unit) > ACTION_CLIP).sum())
    return np.clip(unit, -ACTION_CLIP, ACTION_CLIP).astype(np.float32), clipped


def _transitions(obs, action, next_obs, reward, terminated, done, episode) -> TensorDict:
    n = len(obs)
    return TensorDict(
        {
            "observation": torch.as_tensor(obs, dtype=torch.float32),
            "action": torch.as_tensor(action, dtype=torch.float32),
            "episode": torch.as_tensor(episode, dtype=torch.int64),
            "next": {
                "observation": torch.as_tensor(next_obs, dtype=torch.float32),
                "reward": torch.as_tensor(reward, dtype=torch.float32).reshape(n, 1),
                "terminated": torch.as_tensor(terminated, dtype=torch.bool).reshape(n, 1),
                "done": torch.as_tensor(done, dtype=torch.bool).reshape(n, 1),
            },
        },
        batch_size=[n],
    )


# ----------------------------------------------------------------------------- OGBench


def _parse_ogbench_name(name: str) -> tuple[str, int, str]:
    """``cube-single-play-singletask-task2-v0`` -> (env, task, dataset file stem)."""
    match = re.fullmatch(r"(?P<env>[a-z0-9x-]+?)-(?P<type>play|noisy|navigate|stitch|explore)-singletask(?:-task(?P<task>\d))?-v0", name)
    if match is None or match["env"] not in ENVS:
        raise DatasetError(
            f"ogbench: {name!r} is not an OGBench manipulation single-task name such as "
            f"'cube-single-play-singletask-task2-v0' (environments: {', '.join(ENVS)})"
        )
    env = match["env"]
    task = int(match["task"]) if match["task"] else DEFAULT_TASKS[env]
    return env, task, f"{env}-{match['type']}-v0"


def check_ogbench_file(path: pathlib.Path) -> None:
    """Opens an OGBench ``.npz`` file and checks its keys, lengths and values."""
    if not path.exists():
        raise DatasetError(f"ogbench: dataset file {path} does not exist (make it with `torchrl-pql generate`)")
    try:
        with np.load(path) as file:
            missing = [key for key in ("observations", "actions", "terminals", "qpos") if key not in file.files]
            if missing:
                raise DatasetError(f"{path}: missing key(s) {missing}; it has {sorted(file.files)}")
            arrays = {key: file[key] for key in file.files if key in OGBENCH_KEYS + ("button_states",)}
    except DatasetError:
        raise
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as err:
        raise DatasetError(f"{path}: the file is truncated or corrupt ({err})") from err
    validate_transitions(arrays, str(path))
    if not arrays["terminals"][-1]:
        raise DatasetError(f"{path}: key 'terminals' does not end an episode at the last row (truncated file?)")


def load_ogbench(name: str, path: pathlib.Path, *, task: int | None = None) -> OfflineDataset:
    """Loads an OGBench file through ``ogbench.make_env_and_datasets`` (its reward relabelling)."""
    import ogbench

    _, parsed_task, stem = _parse_ogbench_name(name)
    task = parsed_task if task is None else task
    if not 1 <= task <= 5:
        raise DatasetError(f"ogbench: task must be 1 to 5, got {task}")
    name = f"{stem[:-3]}-singletask-task{task}-v0"  # stem is <env>-<type>-v0
    check_ogbench_file(path)
    env, train, _ = ogbench.make_env_and_datasets(name, dataset_path=str(path), compact_dataset=False)
    where = str(path)
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    action, clipped = _to_unit_actions(train["actions"], low, high, where)
    terminated = train["masks"] == 0
    done = (train["terminals"] > 0) | terminated
    episode = np.concatenate([[0], np.cumsum(train["terminals"][:-1] > 0)])
    data = _transitions(train["observations"], action, train["next_observations"], train["rewards"], terminated, done, episode)
    env.close()
    return OfflineDataset(
        name=f"ogbench:{name}",
        source=where,
        data=data,
        make_env=lambda: ogbench.make_env_and_datasets(name, env_only=True),
        action_low=low,
        action_high=high,
        kind="ogbench",
        clipped_actions=clipped,
    )


class OGBenchExperienceReplay(BaseDatasetExperienceReplay):
    """An OGBench single-task dataset as a TorchRL replay buffer: the ``ogbench`` prefix of
    :func:`torchrl.data.datasets.load_dataset` (registered by ``import torchrl_pql``).

        >>> from torchrl.data.datasets import load_dataset
        >>> buffer = load_dataset("ogbench:cube-single-play-singletask-task2-v0", batch_size=256)  # doctest: +SKIP
        >>> buffer.sample()["action"].shape  # doctest: +SKIP
        torch.Size([256, 5])

    Transitions have the layout of this module's docstring (rewards relabelled by
    OGBench for the task, actions in [-1, 1]); ``offline`` is the
    :class:`OfflineDataset` with the evaluation environment.

    Args:
        dataset_id (str): an OGBench single-task name (``-taskN`` optional).
        batch_size (int, optional): default sampling batch size.

    Keyword Args:
        root (path, optional): directory holding ``<dataset>.npz`` (default
            ``<data dir>/ogbench``); ignored with ``dataset_path``.
        dataset_path (path, optional): an OGBench-format ``.npz`` file to read instead.
        task (int, optional): evaluation task 1-5, overriding the name's.
        sampler, writer, transform, prefetch: as for any TorchRL replay buffer
            (default: uniform sampling with replacement).
    """

    def __init__(self, dataset_id: str, batch_size: int | None = None, *, root=None, dataset_path=None, task: int | None = None,
                 sampler=None, writer=None, transform=None, prefetch: int | None = None) -> None:
        self.dataset_id = dataset_id
        self.root = pathlib.Path(root).expanduser() if root is not None else default_data_dir() / "ogbench"
        self._path = pathlib.Path(dataset_path).expanduser() if dataset_path is not None else self.root / f"{_parse_ogbench_name(dataset_id)[2]}.npz"
        self.offline = load_ogbench(dataset_id, self._path, task=task)
        data = self.offline.data
        super().__init__(
            storage=LazyTensorStorage(data.shape[0]), sampler=sampler or RandomSampler(), writer=writer,
            batch_size=batch_size, transform=transform, prefetch=prefetch,
        )
        self.extend(data)

    @property
    def data_path(self) -> pathlib.Path:
        return self._path

    @property
    def data_path_root(self) -> pathlib.Path:
        return self._path.parent

    def _is_downloaded(self) -> bool:
        return self._path.exists()


# ----------------------------------------------------------------------------- Minari


def _minari_arrays(dataset) -> dict[str, np.ndarray]:
    """Reads every episode with Minari itself, in episode-id order."""
    parts: dict[str, list] = {k: [] for k in ("obs", "next_obs", "action", "reward", "terminated", "truncated", "episode")}
    for episode in sorted(dataset.iterate_episodes(), key=lambda e: e.id):
        obs = np.asarray(episode.observations)
        if obs.dtype == object or obs.ndim != 2:
            raise DatasetError(f"minari:{dataset.spec.dataset_id}: only flat Box observations are supported, got {obs.shape}")
        steps = len(episode.actions)
        parts["obs"].append(obs[:-1])
        parts["next_obs"].append(obs[1:])
        parts["action"].append(np.asarray(episode.actions).reshape(steps, -1))
        parts["reward"].append(np.asarray(episode.rewards))
        parts["terminated"].append(np.asarray(episode.terminations))
        parts["truncated"].append(np.asarray(episode.truncations))
        parts["episode"].append(np.full(steps, episode.id))
    return {k: np.concatenate(v) for k, v in parts.items()}


def load_minari(dataset_id: str, *, root: pathlib.Path, download: bool = True) -> OfflineDataset:
    """Loads a Minari dataset through TorchRL's ``MinariExperienceReplay``.

    torchrl 0.15 returns all-zero storage (it memory-maps an empty copy of the
    data it read). We detect that by comparing with Minari's own episodes and,
    when the storage disagrees, write Minari's values into it; the result is
    then checked equal to what Minari reads.
    """
    import minari
    from torchrl.data.datasets import load_dataset as torchrl_load_dataset

    where = f"minari:{dataset_id}"
    local = dataset_id in minari.list_local_datasets()
    if not local and not download:
        raise DatasetError(f"{where}: not in the local Minari cache ({minari.storage.get_dataset_path()})")
    try:
        dataset = minari.load_dataset(dataset_id, download=not local)
    except Exception as err:  # minari raises several types for unknown or unreachable ids
        raise DatasetError(f"{where}: Minari could not load it ({type(err).__name__}: {err})") from err
    arrays = _minari_arrays(dataset)
    validate_transitions(arrays, where)
    replay = torchrl_load_dataset(  # torchrl's own minari prefix: MinariExperienceReplay
        f"minari:{dataset_id}", batch_size=1, root=str(root), download=True, load_from_local_minari=True
    )
    stored = replay[:]
    expected = {
        "observation": arrays["obs"],
        "action": arrays["action"],
        ("next", "observation"): arrays["next_obs"],
        ("next", "reward"): arrays["reward"].reshape(-1, 1),
        ("next", "terminated"): arrays["terminated"].reshape(-1, 1),
        ("next", "truncated"): arrays["truncated"].reshape(-1, 1),
    }
    n = len(arrays["obs"])

    def matches(td) -> bool:
        return all(np.array_equal(td.get(k).numpy().astype(v.dtype).reshape(v.shape), v) for k, v in expected.items())

    if stored.shape[0] != n:
        raise DatasetError(f"{where}: TorchRL stored {stored.shape[0]} transitions, Minari has {n}")
    if not matches(stored):
        # torchrl 0.15 bug: the memory map is empty. Write Minari's values into TorchRL's storage.
        fixed = stored.clone()
        for key, value in expected.items():
            fixed.set(key, torch.as_tensor(value).to(fixed.get(key).dtype).reshape(fixed.get(key).shape))
        fixed.set(("next", "done"), fixed.get(("next", "terminated")) | fixed.get(("next", "truncated")))
        fixed.set("episode", torch.as_tensor(arrays["episode"]).to(fixed.get("episode").dtype))
        replay.storage.set(torch.arange(n), fixed, set_cursor=False)
        stored = replay[:]
        if not matches(stored):
            raise DatasetError(f"{where}: TorchRL's storage still differs from Minari's episodes after the repair")
    space = dataset.spec.action_space
    low, high = np.asarray(space.low, np.float64).reshape(-1), np.asarray(space.high, np.float64).reshape(-1)
    action, clipped = _to_unit_actions(stored["action"].numpy().astype(np.float64), low, high, where)
    data = _transitions(
        stored["observation"].numpy(),
        action,
        stored["next", "observation"].numpy(),
        stored["next", "reward"].numpy(),
        stored["next", "terminated"].numpy(),
        stored["next", "done"].numpy(),
        stored["episode"].numpy(),
    )
    # D4RL datasets carry reference returns in their metadata (minari.get_normalized_score).
    metadata = dataset.storage.metadata
    ref = None
    if metadata.get("ref_min_score") is not None and metadata.get("ref_max_score") is not None:
        ref = (float(metadata["ref_min_score"]), float(metadata["ref_max_score"]))
    return OfflineDataset(
        name=where,
        source=str(pathlib.Path(replay.data_path_root)),
        data=data,
        make_env=dataset.recover_environment,
        action_low=low,
        action_high=high,
        kind="minari",
        clipped_actions=clipped,
        ref_scores=ref,
    )


# ----------------------------------------------------------------------------- entry point



def load_dataset(
    spec: str,
    *,
    data_dir: str | os.PathLike | None = None,
    task: int | None = None,
    download: bool = True,
) -> OfflineDataset:
    """Loads the dataset a user typed (see the module docstring) through torchrl's
    dataset registry: ``ogbench:`` is :class:`OGBenchExperienceReplay`, ``minari:``
    torchrl's ``MinariExperienceReplay`` (repaired, see :func:`load_minari`); a
    ``.npz`` path is read by the ``ogbench`` entry as ``dataset_path``."""
    from torchrl.data.datasets import load_dataset as torchrl_load_dataset

    data_dir = default_data_dir() if data_dir is None else pathlib.Path(data_dir).expanduser()
    if spec.startswith("minari:"):
        return load_minari(spec[len("minari:"):], root=data_dir / "minari", download=download)
    if spec.startswith("ogbench:"):
        return torchrl_load_dataset(spec, root=data_dir / "ogbench", task=task).offline
    path = pathlib.Path(spec).expanduser()
    if path.suffix == ".npz":
        env = next((e for e in sorted(ENVS, key=len, reverse=True) if path.name.startswith(e + "-")), None)
        if env is None:
            raise DatasetError(f"{path}: the file name must start with an OGBench environment ({', '.join(ENVS)})")
        return torchrl_load_dataset(f"ogbench:{env}-play-singletask-v0", dataset_path=path, task=task).offline
    raise DatasetError(f"unknown dataset {spec!r}: use ogbench:<name>, minari:<id> or a path to an OGBench .npz file")


def register() -> None:
    """Registers the ``ogbench`` prefix with torchrl's dataset registry (idempotent)."""
    from torchrl.data.datasets import register_dataset

    register_dataset("ogbench", OGBenchExperienceReplay, replace=True)
