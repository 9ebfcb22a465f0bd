"""Offline datasets as TorchRL replay buffers: OGBench, Minari and D4RL's gym-mujoco files.

A dataset is addressed by a string:

- ``ogbench:<name>``: any official state-based OGBench dataset or single-task
  name (:data:`OGBENCH_DATASETS`: pointmaze, antmaze, humanoidmaze and antsoccer
  navigate / stitch / explore, cube, scene and puzzle play / noisy), such as
  ``antmaze-large-navigate-singletask-v0``. It resolves as
  ``ogbench.make_env_and_datasets`` does: ``<data_dir>/ogbench/<dataset>.npz``
  (and ``-val.npz``) is used where it exists, which includes the manipulation
  files ``torchrl-pql generate`` writes there; otherwise OGBench's own
  downloader fetches it. Names without ``-taskN``, and dataset names without
  ``singletask``, use OGBench's default task.
- ``minari:<id>``: any Minari dataset id (``mujoco/hopper/medium-v0``,
  ``D4RL/pen/human-v2``), downloaded by Minari (its Hugging Face remote) for
  users with a network or read from the local Minari cache. Dict observations
  (D4RL AntMaze) are flattened in the order of :func:`observation_order`.
- ``d4rl:<name>``: a D4RL gym-mujoco v2 dataset, ``<env>-<level>-v2`` with env
  halfcheetah, hopper or walker2d and level random, medium, medium-replay,
  medium-expert or expert (``hopper-medium-replay-v2``): D4RL's hdf5 file, downloaded
  by TorchRL's ``D4RLExperienceReplay`` and kept under ``<data_dir>/d4rl/<name>``, read
  as ``d4rl.qlearning_dataset`` reads it (see :func:`load_d4rl`).
- a path to an OGBench-format ``.npz`` file whose name starts with the
  environment (``cube-single-play-200ep-v0.npz``); ``task`` picks the task. A
  missing ``-val.npz`` beside it only means no validation data (the summary says so).

Every dataset becomes one flat TensorDict of transitions with TorchRL's keys
``observation``, ``action``, ``("next", "observation" | "reward" | "done" |
"terminated")`` and ``episode``, rewards float32 of shape ``[N, 1]``, actions
mapped to [-1, 1] from the action space's bounds and clipped to
``[-1 + 1e-5, 1 - 1e-5]`` as FQL does (the count is reported).
"""
from __future__ import annotations

import dataclasses
import functools
import os
import pathlib
import re
import types
import warnings
import zipfile
from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.datasets import BaseDatasetExperienceReplay, D4RLExperienceReplay
from torchrl.data.replay_buffers import RandomSampler

from torchrl_pql.data.generate import ENVS

ACTION_CLIP = 1 - 1e-5
DATA_DIR_ENV = "TORCHRL_PQL_DATA"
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
    kind: str  # "ogbench", "minari" or "d4rl"
    clipped_actions: int = 0
    ref_scores: tuple[float, float] | None = None  # D4RL (min, max) reference returns
    validation: TensorDict | None = None  # OGBench's -val.npz split, for held-out checks
    validation_note: str | None = None  # what the summary says about it
    note: str | None = None  # anything else the summary must say about how the data were read
    # Dict observations: the key paths concatenated, in this order, into ``observation``
    # (see :func:`observation_order`); the evaluation env concatenates the same way.
    observation_keys: tuple[tuple[str, ...], ...] | None = None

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
        if self.observation_keys is not None:
            lines.insert(5, f"             (a dict, flattened in the order {', '.join('/'.join(k) for k in self.observation_keys)})")
        if self.validation_note is not None:
            lines.append(f"validation   {self.validation_note}")
        if self.note is not None:
            lines.append(f"note         {self.note}")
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

# OGBench's official state-based datasets (its README's list): environment -> dataset types.
# Powderworld (discrete actions) and the visual-* datasets (pixels) are not for a flow policy
# on state vectors, so they are not listed.
_MAZES = ("medium", "large", "giant", "teleport")
OGBENCH_DATASETS: dict[str, tuple[str, ...]] = {
    **{f"pointmaze-{m}": ("navigate", "stitch") for m in _MAZES},
    **{f"antmaze-{m}": ("navigate", "stitch") + (("explore",) if m != "giant" else ()) for m in _MAZES},
    **{f"humanoidmaze-{m}": ("navigate", "stitch") for m in _MAZES[:3]},
    **{f"antsoccer-{m}": ("navigate", "stitch") for m in ("arena", "medium")},
    **{f"cube-{n}": ("play", "noisy") for n in ("single", "double", "triple", "quadruple")},
    "scene": ("play", "noisy"),
    **{f"puzzle-{n}": ("play", "noisy") for n in ("3x3", "4x4", "4x5", "4x6")},
}
# The task OGBench evaluates when a single-task name has no ``-taskN`` (its environments'
# ``reward_task_id=0``; tests/test_datasets.py checks this table against OGBench).
DEFAULT_TASKS = {
    **{env: 1 for env in OGBENCH_DATASETS if "maze" in env},
    **{env: 4 for env in OGBENCH_DATASETS if env.startswith("antsoccer")},
    **{env: 2 for env in OGBENCH_DATASETS if env.startswith(("cube", "scene"))},
    "puzzle-3x3": 4, "puzzle-4x4": 4, "puzzle-4x5": 2, "puzzle-4x6": 2,
}
OGBENCH_EXAMPLE = "antmaze-large-navigate-singletask-v0"


@dataclasses.dataclass(frozen=True)
class OGBenchName:
    """A parsed OGBench name: ``<env>-<type>[-singletask[-taskN]]-v0``."""

    env: str
    type: str
    task: int

    @property
    def dataset(self) -> str:
        """The dataset (file stem) OGBench downloads: ``antmaze-large-navigate-v0``."""
        return f"{self.env}-{self.type}-v0"

    @property
    def singletask(self) -> str:
        """The single-task dataset name: ``antmaze-large-navigate-singletask-task1-v0``."""
        return f"{self.env}-{self.type}-singletask-task{self.task}-v0"

    @property
    def env_id(self) -> str:
        """The gymnasium id of the evaluation environment: ``antmaze-large-singletask-task1-v0``."""
        return f"{self.env}-singletask-task{self.task}-v0"


def parse_ogbench_name(name: str, task: int | None = None) -> OGBenchName:
    """Parses an official OGBench dataset or single-task name; a dataset name (no
    ``singletask``) means its default task, as a single-task name without ``-taskN`` does."""
    match = re.fullmatch(r"(?P<env>[a-z0-9x-]+?)-(?P<type>[a-z]+)(?P<single>-singletask(?:-task(?P<task>\d+))?)?-v0", name)
    if match is None or match["env"] not in OGBENCH_DATASETS:
        import difflib

        env = match["env"] if match else name.split("-singletask")[0].rsplit("-v0", 1)[0]
        close = difflib.get_close_matches(env, list(OGBENCH_DATASETS), n=1, cutoff=0.6)
        raise DatasetError(
            f"ogbench: {name!r} is not an official OGBench state-based dataset or single-task name such as "
            f"{OGBENCH_EXAMPLE!r}{f' (did you mean {close[0]}?)' if close else ''} (environments: {', '.join(OGBENCH_DATASETS)})"
        )
    env, types = match["env"], OGBENCH_DATASETS[match["env"]]
    if match["type"] not in types:
        raise DatasetError(f"ogbench: {name!r}: OGBench has no {match['type']!r} dataset of {env} (it has {', '.join(types)})")
    task = task if task is not None else int(match["task"]) if match["task"] else DEFAULT_TASKS[env]
    if not 1 <= task <= 5:
        raise DatasetError(f"ogbench: task must be 1 to 5, got {task} ({name!r})")
    return OGBenchName(env, match["type"], task)


def _val_path(path: pathlib.Path) -> pathlib.Path:
    return path.with_name(path.name.replace(".npz", "-val.npz"))  # as ogbench.make_env_and_datasets names it


def download_ogbench(name: OGBenchName, root: pathlib.Path) -> pathlib.Path:
    """``<root>/<dataset>.npz`` and its ``-val.npz``, fetched by OGBench's own downloader
    (``ogbench.download_datasets``, what ``make_env_and_datasets`` calls) when either is
    missing; a present training file is used even if its ``-val.npz`` cannot be fetched.
    A failed download is one line naming the file, where it would be saved and, for the
    manipulation play datasets, the ``torchrl-pql generate`` command that makes it."""
    import http.client
    import urllib.error

    import ogbench
    from ogbench.utils import DATASET_URL

    path = root / f"{name.dataset}.npz"
    if path.exists() and _val_path(path).exists():
        return path
    try:
        ogbench.download_datasets([name.dataset], dataset_dir=str(root))
    except (urllib.error.URLError, http.client.HTTPException, OSError) as err:
        for partial in root.glob(f"{name.dataset}*.npz.tmp"):  # what the downloader leaves behind
            partial.unlink()
        if not path.exists():  # (a training file without its -val.npz trains without validation data)
            hint = ""
            if name.type == "play" and name.env in ENVS:
                hint = f"; or make it here with `torchrl-pql generate {name.env} --data-dir {root.parent}`"
            reason = " ".join(f"{type(err).__name__}: {err}".split())
            raise DatasetError(
                f"ogbench: {path.name} is missing and its download from {DATASET_URL}/{path.name} failed ({reason}); "
                f"it would be saved as {path}{hint}"
            ) from err
    return path


def check_ogbench_file(path: pathlib.Path) -> None:
    """Opens an OGBench ``.npz`` file and checks its keys, lengths and values."""
    if not path.exists():
        raise DatasetError(f"ogbench: dataset file {path} does not exist")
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


def _ogbench_split(path: pathlib.Path, name: OGBenchName, env, low, high) -> tuple[TensorDict, int]:
    """One OGBench file as transitions, relabelled for the task by OGBench itself: this is
    ``ogbench.make_env_and_datasets(..., dataset_path=...)`` for one file, so that a
    missing ``-val.npz`` does not stop training."""
    import ogbench
    from ogbench.relabel_utils import relabel_dataset

    check_ogbench_file(path)
    split = ogbench.load_dataset(str(path), compact_dataset=False, add_info=True)
    relabel_dataset(name.env_id, env, split)
    action, clipped = _to_unit_actions(split["actions"], low, high, str(path))
    terminated = split["masks"] == 0
    done = (split["terminals"] > 0) | terminated
    episode = np.concatenate([[0], np.cumsum(split["terminals"][:-1] > 0)])
    return _transitions(split["observations"], action, split["next_observations"], split["rewards"], terminated, done, episode), clipped


def load_ogbench(name: str, path: pathlib.Path, *, task: int | None = None) -> OfflineDataset:
    """Loads an OGBench file (and its ``-val.npz`` where it exists) with OGBench's reward
    relabelling for the single task.

    Reward and success timing are OGBench 1.2's: the relabelled reward of a transition is
    ``successes(s) - number of subtasks`` (locomotion: ``success(s) - 1``) of the state
    *before* the action, ``mask = 0`` where ``s`` succeeds, and the single-task
    environments (``success_timing="pre"``) reward and terminate the same way. OGBench
    1.1.0, which the reference FQL pinned, had the datasets labelled identically but its
    environments judged the state *after* the action, so there a successful evaluation
    episode ends one step earlier with a return higher by one; success rates agree,
    except for a goal first reached by the very last action of an episode, which 1.1.0
    counts and 1.2 does not.
    """
    import ogbench

    parsed = parse_ogbench_name(name, task)
    env = ogbench.make_env_and_datasets(parsed.singletask, env_only=True)
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    data, clipped = _ogbench_split(path, parsed, env, low, high)
    val_path = _val_path(path)
    validation, note = None, f"none: {val_path} is missing, training without validation data"
    if val_path.exists():
        validation, _ = _ogbench_split(val_path, parsed, env, low, high)
        note = f"{validation.shape[0]:,} transitions ({val_path})"
    env.close()
    return OfflineDataset(
        name=f"ogbench:{parsed.singletask}",
        source=str(path),
        data=data,
        make_env=lambda: ogbench.make_env_and_datasets(parsed.singletask, env_only=True),
        action_low=low,
        action_high=high,
        kind="ogbench",
        clipped_actions=clipped,
        validation=validation,
        validation_note=note,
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
        dataset_id (str): an official OGBench dataset or single-task name (``-taskN``
            optional; a dataset name means its default task).
        batch_size (int, optional): default sampling batch size.

    Keyword Args:
        root (path, optional): directory holding ``<dataset>.npz`` (default
            ``<data dir>/ogbench``); ignored with ``dataset_path``.
        download (bool, optional): fetch a missing file with OGBench's downloader
            (default ``True``).
        dataset_path (path, optional): an OGBench-format ``.npz`` file to read instead.
        task (int, optional): evaluation task 1-5, overriding the name's.
        sampler, writer, transform, prefetch: as for any TorchRL replay buffer
            (default: uniform sampling with replacement).
    """

    def __init__(self, dataset_id: str, batch_size: int | None = None, *, root=None, dataset_path=None, task: int | None = None,
                 download: bool = True, sampler=None, writer=None, transform=None, prefetch: int | None = None) -> None:
        self.dataset_id = dataset_id
        self.root = pathlib.Path(root).expanduser() if root is not None else default_data_dir() / "ogbench"
        if dataset_path is not None:
            self._path = pathlib.Path(dataset_path).expanduser()
        else:
            name = parse_ogbench_name(dataset_id, task)
            self._path = self.root / f"{name.dataset}.npz"
            if download:
                download_ogbench(name, self.root)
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


def observation_order(observation) -> list[tuple[str, ...]]:
    """The key paths of a (nested) dict observation in the fixed order it is flattened:
    at every level ``observation`` first, then the other keys sorted. D4RL AntMaze's
    ``{observation, achieved_goal, desired_goal}`` becomes ``observation`` (the ant's
    state), ``achieved_goal`` (its x, y), ``desired_goal`` (the goal's x, y). A flat
    observation is the single path ``()``."""
    if not isinstance(observation, dict):
        return [()]
    keys = sorted(observation, key=lambda k: (k != "observation", k))
    return [(key, *rest) for key in keys for rest in observation_order(observation[key])]


def _leaf(observation, path: tuple[str, ...]):
    for key in path:
        observation = observation[key]
    return np.asarray(observation)


def _minari_arrays(dataset) -> tuple[dict, list[tuple[str, ...]]]:
    """Reads every episode with Minari itself, in episode-id order: TorchRL's keys
    (observations per key path of :func:`observation_order`) to arrays, and the order."""
    where = f"minari:{dataset.spec.dataset_id}"
    parts: dict = {}
    order = None
    for episode in sorted(dataset.iterate_episodes(), key=lambda e: e.id):
        order = order or observation_order(episode.observations)
        steps = len(episode.actions)
        values = {}
        for path in order:
            obs = _leaf(episode.observations, path)
            if obs.dtype == object or obs.ndim != 2:
                key = "/".join(("observations",) + path)
                raise DatasetError(f"{where}: key {key!r} is not a vector per step (shape {obs.shape}, dtype {obs.dtype})")
            values[("observation", *path)] = obs[:-1]
            values[("next", "observation", *path)] = obs[1:]
        values["action"] = np.asarray(episode.actions).reshape(steps, -1)
        values[("next", "reward")] = np.asarray(episode.rewards).reshape(steps, 1)
        values[("next", "terminated")] = np.asarray(episode.terminations).reshape(steps, 1)
        values[("next", "truncated")] = np.asarray(episode.truncations).reshape(steps, 1)
        values["episode"] = np.full(steps, episode.id)
        for key, value in values.items():
            parts.setdefault(key, []).append(value)
    if order is None:
        raise DatasetError(f"{where}: the dataset has no episodes")
    return {k: np.concatenate(v) for k, v in parts.items()}, order


class _IntJointTypes(types.ModuleType):
    """MuJoCo as gymnasium-robotics' joint helpers mean it: every attribute is MuJoCo's,
    except that the joint types in ``mjtJoint`` are plain ints."""

    def __init__(self, mujoco):
        super().__init__(mujoco.__name__)
        self._mujoco = mujoco
        self.mjtJoint = types.SimpleNamespace(**{name: int(value) for name, value in mujoco.mjtJoint.__members__.items()})

    def __getattr__(self, name):
        return getattr(self._mujoco, name)


def import_gymnasium_robotics():
    """Imports gymnasium-robotics, which registers D4RL's Adroit, Kitchen and AntMaze environments.

    Written here because no gymnasium-robotics release has the fix yet: from MuJoCo 3.12 on
    (pybind11 3.1), ``mjtJoint.mjJNT_HINGE == numpy.int32(3)`` is False, so the joint helpers of
    gymnasium-robotics 1.4.2 (``assert joint_type in (mjJNT_HINGE, mjJNT_SLIDE)``) reject every
    hinge and slide joint and ``FrankaKitchen-v1`` cannot reset. Where MuJoCo has that behaviour,
    the helpers' module sees the joint types as plain ints, the comparison they mean; nothing
    else changes.
    """
    import gymnasium_robotics
    import mujoco
    from gymnasium_robotics.utils import mujoco_utils

    hinge = mujoco.mjtJoint.mjJNT_HINGE
    if not hinge == np.int32(int(hinge)) and not isinstance(mujoco_utils.mujoco, _IntJointTypes):
        mujoco_utils.mujoco = _IntJointTypes(mujoco)
    return gymnasium_robotics


def _make_minari_env(dataset):
    def make_env():
        import_gymnasium_robotics()
        return dataset.recover_environment()

    return make_env


def load_minari(dataset_id: str, *, root: pathlib.Path, download: bool = True) -> OfflineDataset:
    """Loads a Minari dataset through TorchRL's ``MinariExperienceReplay``.

    torchrl 0.15 returns all-zero storage (it memory-maps an empty copy of the
    data it read). We detect that by comparing with Minari's own episodes and,
    when the storage disagrees, write Minari's values into it; the result is
    then checked equal to what Minari reads. Dict observations are stored by
    TorchRL as nested keys and flattened here (:func:`observation_order`).
    """
    import minari
    from torchrl.data.datasets import load_dataset as torchrl_load_dataset

    where = f"minari:{dataset_id}"
    local = dataset_id in minari.list_local_datasets()
    if not local and not download:
        raise DatasetError(f"{where}: not in the local Minari cache ({minari.storage.get_dataset_path()})")
    from huggingface_hub.utils import logging as hub_logging  # Minari's remote client

    level = hub_logging.get_verbosity()
    hub_logging.set_verbosity_error()  # its per-retry warnings would precede our one-line error
    try:
        dataset = minari.load_dataset(dataset_id, download=not local)
    except Exception as err:  # minari raises several types for unknown or unreachable ids
        reason = " ".join(f"{type(err).__name__}: {err}".split())
        target = minari.storage.get_dataset_path(dataset_id)
        raise DatasetError(f"{where}: Minari could not load it ({reason}); it would be saved in {target}") from err
    finally:
        hub_logging.set_verbosity(level)
    expected, order = _minari_arrays(dataset)
    validate_transitions({"/".join(k) if isinstance(k, tuple) else k: v for k, v in expected.items()}, where)
    replay = torchrl_load_dataset(  # torchrl's own minari prefix: MinariExperienceReplay
        f"minari:{dataset_id}", batch_size=1, root=str(root), download=True, load_from_local_minari=True
    )
    stored = replay[:]
    n = len(expected["action"])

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
        replay.storage.set(torch.arange(n), fixed, set_cursor=False)
        stored = replay[:]
        if not matches(stored):
            raise DatasetError(f"{where}: TorchRL's storage still differs from Minari's episodes after the repair")
    space = dataset.spec.action_space
    low, high = np.asarray(space.low, np.float64).reshape(-1), np.asarray(space.high, np.float64).reshape(-1)
    action, clipped = _to_unit_actions(stored["action"].numpy().astype(np.float64), low, high, where)

    def flat(prefix: tuple[str, ...]) -> np.ndarray:
        return np.concatenate([stored.get((*prefix, *path)).numpy().reshape(n, -1) for path in order], axis=-1)

    data = _transitions(
        flat(("observation",)),
        action,
        flat(("next", "observation")),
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
        make_env=_make_minari_env(dataset),
        action_low=low,
        action_high=high,
        kind="minari",
        clipped_actions=clipped,
        ref_scores=ref,
        observation_keys=None if order == [()] else tuple(order),
    )


# ----------------------------------------------------------------------------- D4RL gym-mujoco

# D4RL's gym-mujoco environments and the Gymnasium environment each evaluates on (see load_d4rl).
D4RL_ENVS = {"halfcheetah": "HalfCheetah-v4", "hopper": "Hopper-v4", "walker2d": "Walker2d-v4"}
D4RL_LEVELS = ("random", "medium", "medium-replay", "medium-expert", "expert")
# D4RL's normalized-score references, (REF_MIN_SCORE, REF_MAX_SCORE) of d4rl/infos.py, the same
# for every level. Written here: D4RL itself needs gym < 0.25 and mujoco-py (MuJoCo 2.1's binaries,
# on no package index), so it is not a dependency, and neither torchrl nor Minari ships these numbers.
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


def make_d4rl_env(env: str):
    """Gymnasium's MuJoCo environment for a D4RL gym-mujoco dataset, 1000-step episodes (see :func:`load_d4rl`)."""
    import gymnasium

    with warnings.catch_warnings():  # -v4 is the version D4RL's data match, not an oversight
        warnings.filterwarnings("ignore", message=".*is out of date", category=DeprecationWarning)
        return gymnasium.make(D4RL_ENVS[env], max_episode_steps=1000)


def unflagged_ends(next_obs: np.ndarray, following: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Rows that end an episode without a terminal or timeout flag: their next observation
    is not the following row's observation (``following[i]``), though ``ends[i]`` is False.
    "Not" means more than 1e-6 apart in Euclidean norm, FQL's test in its ``get_dataset``."""
    return ~ends & (np.linalg.norm(next_obs.astype(np.float64) - following, axis=-1) > 1e-6)


def check_d4rl_file(raw: TensorDict, where: str, observation_shape: tuple, action_shape: tuple) -> None:
    """Checks a D4RL file's contents (TorchRL's TensorDict of it) before TorchRL reads them:
    its keys, their lengths, shapes and values (``next_observations`` too, when the file
    has it: it must have the observations' shape)."""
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


class _CheckedD4RLExperienceReplay(D4RLExperienceReplay):
    """TorchRL's D4RL dataset, with ``check`` called on the downloaded file's contents first."""

    def __init__(self, dataset_id: str, *, check: Callable[[TensorDict], None], **kwargs) -> None:
        self._check = check
        super().__init__(dataset_id, **kwargs)

    def _process_data_from_env(self, dataset, env=None):  # where torchrl hands over the file's contents
        self._check(dataset)
        return super()._process_data_from_env(dataset, env)


def load_d4rl(name: str, *, root: pathlib.Path, download: bool = True) -> OfflineDataset:
    """Loads a D4RL gym-mujoco v2 dataset with TorchRL's ``D4RLExperienceReplay``
    (``direct_download=True``: D4RL's hdf5 file from its URL, memory-mapped under
    ``<root>/<name>``), as the reference FQL reads it, ``d4rl.qlearning_dataset(env)``
    with ``terminate_on_end=False``:

    - Rows whose ``timeouts`` flag is set are dropped: the step limit cut the episode
      there, so the row has no following observation (TorchRL keeps them, with
      ``("next", "truncated")`` set and the next observation zeroed).
    - The file's last row is dropped (TorchRL does; qlearning_dataset has no row after it).
    - The next observation: TorchRL takes the file's ``next_observations``, qlearning_dataset
      the following row's observation. They agree at every row inside an episode. Where
      they differ at a row with neither flag, an episode ended there unflagged (the join
      of medium-expert's two halves is where that can happen): qlearning_dataset would
      pair the row with another episode's observation, so the file's next observation is
      kept, the row ends its episode, and the summary counts such rows. At a terminal
      row TorchRL's next observation is zeros where qlearning_dataset has the next
      episode's first observation; the mask ``1 - terminals`` multiplies either away.
    - ``terminated`` is the file's ``terminals`` (mask ``1 - terminals``) and the reward the
      file's ``rewards``, unchanged; ``done`` is ``terminated`` (no timeout row is left).

    ``episode`` numbers the file's episodes (each ends at a terminal, timeout or unflagged end).
    Actions are mapped from the environment's bounds (already [-1, 1]) and clipped, as
    everywhere. The file's keys, lengths, shapes and values are checked before TorchRL
    reads it, and a bad one stops with the file and key named.

    Evaluation runs on Gymnasium's ``HalfCheetah-v4``, ``Hopper-v4`` or ``Walker2d-v4``
    with 1000-step episodes. D4RL's data and environments are gym's mujoco-py ones (its
    v2/v3 environments, which share model, reward and termination); Gymnasium's v4 is v3
    on the ``mujoco`` bindings, while v5 changed models and rewards (Walker2d's right foot
    friction, Hopper's reward on the unhealthy step). Scores are normalized by D4RL's
    references (:data:`D4RL_REF_SCORES`).
    """
    import http.client
    import urllib.error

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
    previous = os.environ.get("D4RL_DATASET_DIR")  # torchrl points it at its temporary download directory
    try:
        replay = _CheckedD4RLExperienceReplay(
            name, check=lambda raw: check_d4rl_file(raw, file, *shapes),
            batch_size=1, direct_download=True, root=str(root), download=download,
        )
    except (urllib.error.URLError, http.client.HTTPException, OSError) as err:
        reason = " ".join(f"{type(err).__name__}: {err}".split())
        raise DatasetError(f"{where}: the download of {url} failed ({reason}); it would be saved as {target}") from err
    finally:
        if previous is None:
            os.environ.pop("D4RL_DATASET_DIR", None)
        else:
            os.environ["D4RL_DATASET_DIR"] = previous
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
        action, clipped = _to_unit_actions(stored["action"].numpy()[keep].astype(np.float64), low, high, file)
    except DatasetError as err:  # torchrl has stored the file by now: say where
        raise DatasetError(f"{err}; torchrl's copy of the file is {target}") from err
    reward = stored["next", "reward"].numpy()[keep]
    data = _transitions(obs[keep], action, next_obs[keep], reward, terminated[keep], terminated[keep], episode[keep])
    return OfflineDataset(
        name=where,
        source=f"{target} (from {url})",
        data=data,
        make_env=functools.partial(make_d4rl_env, env_name),
        action_low=low,
        action_high=high,
        kind="d4rl",
        clipped_actions=clipped,
        ref_scores=D4RL_REF_SCORES[env_name],
        note=(f"{int(unflagged.sum()):,} rows end an episode with no terminal or timeout flag (the file's "
              "next_observations is not the following row's observation): kept with the file's next observation"
              if unflagged.any() else None),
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
    torchrl's ``MinariExperienceReplay`` (repaired, see :func:`load_minari`), ``d4rl:``
    torchrl's ``D4RLExperienceReplay`` (see :func:`load_d4rl`); a ``.npz`` path is read
    by the ``ogbench`` entry as ``dataset_path``."""
    from torchrl.data.datasets import load_dataset as torchrl_load_dataset

    data_dir = default_data_dir() if data_dir is None else pathlib.Path(data_dir).expanduser()
    if spec.startswith("minari:"):
        return load_minari(spec[len("minari:"):], root=data_dir / "minari", download=download)
    if spec.startswith("d4rl:"):
        return load_d4rl(spec[len("d4rl:"):], root=data_dir / "d4rl", download=download)
    if spec.startswith("ogbench:"):
        return torchrl_load_dataset(spec, root=data_dir / "ogbench", task=task, download=download).offline
    path = pathlib.Path(spec).expanduser()
    if path.suffix == ".npz":
        env = next((e for e in sorted(OGBENCH_DATASETS, key=len, reverse=True) if path.name.startswith(e + "-")), None)
        if env is None:
            raise DatasetError(f"{path}: the file name must start with an OGBench environment ({', '.join(OGBENCH_DATASETS)})")
        kind = next((t for t in OGBENCH_DATASETS[env] if path.name.startswith(f"{env}-{t}-")), OGBENCH_DATASETS[env][0])
        return torchrl_load_dataset(f"ogbench:{env}-{kind}-singletask-v0", dataset_path=path, task=task).offline
    raise DatasetError(f"unknown dataset {spec!r}: use ogbench:<name>, minari:<id>, d4rl:<name> or a path to an OGBench .npz file")


def register() -> None:
    """Registers the ``ogbench`` prefix with torchrl's dataset registry (idempotent)."""
    from torchrl.data.datasets import register_dataset

    register_dataset("ogbench", OGBenchExperienceReplay, replace=True)
