"""Minari datasets (the D4RL family among them) through torchrl's ``MinariExperienceReplay``."""
from __future__ import annotations

import pathlib
import types

import numpy as np
import torch

from torchrl_pql.data.common import DatasetError, OfflineDataset, to_unit_actions, transitions, validate_transitions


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
        hub="minari",
        clipped_actions=clipped,
        ref_scores=ref,
        observation_keys=None if order == [()] else tuple(order),
    )
