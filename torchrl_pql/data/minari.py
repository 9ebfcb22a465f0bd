"""Minari datasets (the D4RL family among them) through torchrl's ``MinariExperienceReplay``."""
from __future__ import annotations

import functools
import operator
import pathlib

import numpy as np
from torchrl.data.datasets import load_dataset as torchrl_load_dataset

from torchrl_pql._compat import import_gymnasium_robotics, quiet_hub_retries, repair_minari_storage
from torchrl_pql.data.common import DatasetError, OfflineDataset, one_line, to_unit_actions, transitions, validate_transitions
from torchrl_pql.extras import require


def observation_order(observation) -> list[tuple[str, ...]]:
    """The key paths of a (nested) dict observation in the fixed order it is flattened: at every level ``observation``
    first, then the other keys sorted. D4RL AntMaze's ``{observation, achieved_goal, desired_goal}`` becomes
    ``observation`` (the ant's state), ``achieved_goal`` (its x, y), ``desired_goal`` (the goal's x, y). A flat
    observation is the single path ``()``."""
    if not isinstance(observation, dict):
        return [()]
    keys = sorted(observation, key=lambda k: (k != "observation", k))
    return [(key, *rest) for key in keys for rest in observation_order(observation[key])]


def _minari_arrays(dataset) -> tuple[dict, list[tuple[str, ...]]]:
    """Reads every episode with Minari itself, in episode-id order: TorchRL's keys (observations per key path of
    :func:`observation_order`) to arrays, and the order."""
    where = f"minari:{dataset.spec.dataset_id}"
    parts: dict = {}
    order = None
    for episode in sorted(dataset.iterate_episodes(), key=lambda e: e.id):
        order = order or observation_order(episode.observations)
        steps = len(episode.actions)
        values = {}
        for path in order:
            obs = np.asarray(functools.reduce(operator.getitem, path, episode.observations))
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


def _recover_minari_env(dataset, **kwargs):
    import_gymnasium_robotics()
    return dataset.recover_environment(**kwargs)


def load_minari(dataset_id: str, *, root: pathlib.Path, download: bool = True) -> OfflineDataset:
    """Loads a Minari dataset through TorchRL's ``MinariExperienceReplay``.

    torchrl 0.15 returns all-zero storage, which :func:`~torchrl_pql._compat.repair_minari_storage` rewrites from Minari's
    own episodes. Dict observations are stored by TorchRL as nested keys and flattened here (:func:`observation_order`).
    """
    require("minari", "minari: datasets")
    import minari

    where = f"minari:{dataset_id}"
    local = dataset_id in minari.list_local_datasets()
    if not local and not download:
        raise DatasetError(f"{where}: not in the local Minari cache ({minari.storage.get_dataset_path()})")
    try:
        with quiet_hub_retries():  # its per-retry warnings would precede our one-line error
            dataset = minari.load_dataset(dataset_id, download=not local)
    except Exception as err:  # minari raises several types for unknown or unreachable ids
        target = minari.storage.get_dataset_path(dataset_id)
        raise DatasetError(f"{where}: Minari could not load it ({one_line(err)}); it would be saved in {target}") from err
    expected, order = _minari_arrays(dataset)
    validate_transitions({"/".join(k) if isinstance(k, tuple) else k: v for k, v in expected.items()}, where)
    replay = torchrl_load_dataset(  # torchrl's own minari prefix: MinariExperienceReplay
        f"minari:{dataset_id}", batch_size=1, root=str(root), download=True, load_from_local_minari=True
    )
    n = len(expected["action"])
    if len(replay) != n:
        raise DatasetError(f"{where}: TorchRL stored {len(replay)} transitions, Minari has {n}")
    stored = repair_minari_storage(replay, expected)
    if stored is None:
        raise DatasetError(f"{where}: TorchRL's storage still differs from Minari's episodes after the repair")
    space = dataset.spec.action_space
    low, high = np.asarray(space.low, np.float64).reshape(-1), np.asarray(space.high, np.float64).reshape(-1)
    action, clipped = to_unit_actions(stored["action"].numpy().astype(np.float64), low, high, where)

    def flat(prefix: tuple[str, ...]) -> np.ndarray:
        return np.concatenate([stored.get((*prefix, *path)).numpy().reshape(n, -1) for path in order], axis=-1)

    data = transitions(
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
    ref = [metadata.get(f"ref_{bound}_score") for bound in ("min", "max")]
    return OfflineDataset(
        name=where,
        source=str(pathlib.Path(replay.data_path_root)),
        data=data,
        make_env=functools.partial(_recover_minari_env, dataset),
        action_low=low,
        action_high=high,
        hub="minari",
        clipped_actions=clipped,
        ref_scores=None if any(r is None for r in ref) else (float(ref[0]), float(ref[1])),
        observation_keys=None if order == [()] else tuple(order),
    )
