"""What every data hub's loader shares: :class:`OfflineDataset` (transitions plus how to make the
environment and score it), the checks of transitions, and the mapping of actions to [-1, 1]."""
from __future__ import annotations

import dataclasses
import os
import pathlib
from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler

ACTION_CLIP = 1 - 1e-5
DATA_DIR_ENV = "TORCHRL_PQL_DATA"


class DatasetError(ValueError):
    """A dataset that cannot be trained on; the message names the file, key or rows."""


def one_line(err: BaseException) -> str:
    """``Type: message`` on one line, for an error quoted inside ours."""
    return " ".join(f"{type(err).__name__}: {err}".split())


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
    make_env: Callable[..., object]  # keyword arguments go to gymnasium.make (render_mode, width, height)
    action_low: np.ndarray
    action_high: np.ndarray
    hub: str  # where it came from: "ogbench", "minari" or "d4rl"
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


def to_unit_actions(action: np.ndarray, low: np.ndarray, high: np.ndarray, where: str) -> tuple[np.ndarray, int]:
    """Actions mapped to [-1, 1] and clipped to +-ACTION_CLIP, with the count clipped; values outside
    ``[low, high]`` are an error naming the rows."""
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


def transitions(obs, action, next_obs, reward, terminated, done, episode) -> TensorDict:
    """One flat TensorDict of transitions in TorchRL's keys (see ``torchrl_pql.data``); arrays that
    are float32 already are shared, not copied."""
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
