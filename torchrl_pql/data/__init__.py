"""Offline datasets as TorchRL replay buffers: OGBench, Minari and D4RL's gym-mujoco files.

A dataset is addressed by a string:

- ``ogbench:<name>``: any official state-based OGBench dataset or single-task name (:data:`OGBENCH_DATASETS`: pointmaze,
  antmaze, humanoidmaze and antsoccer navigate / stitch / explore, cube, scene and puzzle play / noisy), such as
  ``antmaze-large-navigate-singletask-v0``. It resolves as ``ogbench.make_env_and_datasets`` does:
  ``<data_dir>/ogbench/<dataset>.npz`` (and ``-val.npz``) is used where it exists, which includes the manipulation files
  ``torchrl-pql generate`` writes there; otherwise OGBench's own downloader fetches it. Names without ``-taskN``, and
  dataset names without ``singletask``, use OGBench's default task.
- ``minari:<id>``: any Minari dataset id (``mujoco/hopper/medium-v0``, ``D4RL/pen/human-v2``), downloaded by Minari (its
  Hugging Face remote) for users with a network or read from the local Minari cache. Dict observations (D4RL AntMaze)
  are flattened in the order of :func:`observation_order`.
- ``d4rl:<name>``: a D4RL gym-mujoco v2 dataset, ``<env>-<level>-v2`` with env halfcheetah, hopper or walker2d and level
  random, medium, medium-replay, medium-expert or expert (``hopper-medium-replay-v2``): D4RL's hdf5 file, downloaded by
  TorchRL's ``D4RLExperienceReplay`` and kept under ``<data_dir>/d4rl/<name>``, read as ``d4rl.qlearning_dataset`` reads
  it (:func:`load_d4rl`).
- a path to an OGBench-format ``.npz`` file whose name starts with the environment (``cube-single-play-200ep-v0.npz``);
  ``task`` picks the task. A missing ``-val.npz`` beside it only means no validation data (the summary says so).

Every dataset becomes one flat TensorDict of transitions with TorchRL's keys ``observation``, ``action``,
``("next", "observation" | "reward" | "done" | "terminated")`` and ``episode``, rewards float32 of shape ``[N, 1]``,
actions mapped to [-1, 1] from the action space's bounds and clipped to ``[-1 + 1e-5, 1 - 1e-5]`` as FQL does (the count
is reported).
"""
from __future__ import annotations

import os
import pathlib

from torchrl.data.datasets import load_dataset as torchrl_load_dataset
from torchrl.data.datasets import register_dataset

from torchrl_pql.data.common import ACTION_CLIP, DATA_DIR_ENV, DatasetError, OfflineDataset, default_data_dir
from torchrl_pql.data.d4rl import load_d4rl
from torchrl_pql.data.minari import load_minari
from torchrl_pql.data.ogbench import OGBENCH_DATASETS, OGBenchExperienceReplay


def _ogbench(name: str, *, root: pathlib.Path, download: bool, task: int | None = None) -> OfflineDataset:
    return torchrl_load_dataset(f"ogbench:{name}", root=root, task=task, download=download).offline


# prefix -> loader(name, *, root=<data dir>/<prefix>, download[, task]); each wraps a torchrl replay buffer
HUBS = {"ogbench": _ogbench, "minari": load_minari, "d4rl": load_d4rl}


def load_dataset(spec: str, *, data_dir: str | os.PathLike | None = None, task: int | None = None,
                 download: bool = True) -> OfflineDataset:
    """Loads the dataset a user typed (see the module docstring): ``<prefix>:<name>`` by the prefix's loader in
    :data:`HUBS` (``ogbench:`` through torchrl's dataset registry, :class:`OGBenchExperienceReplay`; ``minari:``
    torchrl's ``MinariExperienceReplay``, repaired, see :func:`~torchrl_pql.data.minari.load_minari`; ``d4rl:``
    torchrl's ``D4RLExperienceReplay``, see :func:`~torchrl_pql.data.d4rl.load_d4rl`), under ``<data_dir>/<prefix>``; a
    ``.npz`` path by the ``ogbench`` entry as ``dataset_path``. ``task`` is OGBench's evaluation task."""
    data_dir = default_data_dir() if data_dir is None else pathlib.Path(data_dir).expanduser()
    prefix, colon, name = spec.partition(":")
    if colon and prefix in HUBS:
        if task is not None and prefix != "ogbench":
            raise DatasetError(f"{spec}: task {task} given, but only OGBench datasets have evaluation tasks")
        return HUBS[prefix](name, root=data_dir / prefix, download=download, **({} if task is None else {"task": task}))
    path = pathlib.Path(spec).expanduser()
    return torchrl_load_dataset(hub_name(spec), dataset_path=path, task=task).offline


def hub_name(spec: str) -> str:
    """The ``<prefix>:<name>`` a spec loads as, without loading it (what the per-task presets
    match): the spec itself, or for an ``.npz`` path the OGBench dataset its file name starts with."""
    prefix, colon, _ = spec.partition(":")
    if colon and prefix in HUBS:
        return spec
    path = pathlib.Path(spec).expanduser()
    if path.suffix != ".npz":
        raise DatasetError(f"unknown dataset {spec!r}: use ogbench:<name>, minari:<id>, d4rl:<name> or a path to an OGBench .npz file")
    env = next((e for e in sorted(OGBENCH_DATASETS, key=len, reverse=True) if path.name.startswith(e + "-")), None)
    if env is None:
        raise DatasetError(f"{path}: the file name must start with an OGBench environment ({', '.join(OGBENCH_DATASETS)})")
    kind = next((t for t in OGBENCH_DATASETS[env] if path.name.startswith(f"{env}-{t}-")), OGBENCH_DATASETS[env][0])
    return f"ogbench:{env}-{kind}-singletask-v0"


def register() -> None:
    """Registers the ``ogbench`` prefix with torchrl's dataset registry (idempotent); importing this
    package (or any of its modules) does it."""
    register_dataset("ogbench", OGBenchExperienceReplay, replace=True)


register()  # torchrl.data.datasets.load_dataset("ogbench:<name>")


__all__ = ["ACTION_CLIP", "DATA_DIR_ENV", "DatasetError", "OfflineDataset", "OGBenchExperienceReplay", "default_data_dir",
           "load_dataset", "register"]
