"""FQL's online phase through torchrl: the replay buffer that mixes the offline dataset with online transitions, and the
collector that gathers them.

After ``trainer.steps`` offline updates, torchrl's ``OfflineToOnlineTrainer`` steps a
:class:`~torchrl.collectors.Collector` one environment step per gradient step (``trainer.online_steps`` of them) and
routes each transition to the online part of the buffer through torchrl's ``OfflineToOnlineReplayBufferHook``; the loss
is the same in both phases. FQL's online choices (its ``main.py``):

- exploration is the one-step policy's own input noise: the collector runs the training ``OneStepPolicy``, which draws
  ``z ~ N(0, I)`` per step and clips ``mu(s, z)`` to [-1, 1];
- ``data.balanced_sampling`` off (FQL's default): one buffer of offline plus online transitions sampled uniformly
  (:class:`UniformMixedReplayBuffer`); on: half of every batch offline, half online (torchrl's
  ``OfflineToOnlineReplayBuffer`` sampling), optionally annealed to all online over ``data.anneal_steps`` (torchrl's
  ``OfflineToOnlineAnnealHook``).
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, is_tensor_collection
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, OfflineToOnlineReplayBuffer, ReplayBuffer, TensorStorage
from torchrl.data.replay_buffers import RandomSampler

from torchrl_pql._compat import set_offline_fraction
from torchrl_pql.checkpoints import ResumeMismatch
from torchrl_pql.data import OfflineDataset
from torchrl_pql.evaluate import make_torchrl_env


class MixedReplayBuffer(OfflineToOnlineReplayBuffer):
    """torchrl's ``OfflineToOnlineReplayBuffer`` (its sampling unchanged) with checkpoint state: the online rows
    collected so far and the current offline fraction; never the offline data.

    torchrl's ``OfflineToOnlineReplayBufferHook`` saves the online storage whole, its allocated capacity included, so a
    run resumed with a larger ``trainer.online_steps`` silently loses every transition past the old capacity
    (``tests/test_online.py``). Here the rows are saved and re-added to the configured storage; more rows than it holds
    is an error naming the key.
    """

    fraction_in_state = True  # the balanced share torchrl anneals; the uniform buffer samples by sizes instead

    def state_dict(self) -> dict:
        rows = len(self.online_buffer)
        state = {"rows": rows, **({"offline_fraction": self.offline_fraction} if self.fraction_in_state else {})}
        if rows:
            state["online"] = self.online_buffer[:rows]
        return state

    def load_state_dict(self, state: dict) -> None:
        rows, capacity = int(state["rows"]), self.online_buffer.storage.max_size
        if rows > capacity:
            raise ResumeMismatch(f"config: trainer.online_steps is smaller than the {rows} online transitions "
                             "the checkpoint holds; resume with at least as many")
        self.online_buffer.empty()
        if rows:
            online = state["online"]  # a dict of tensors once read back from disk
            self.online_buffer.extend(online if is_tensor_collection(online) else TensorDict(online, batch_size=[rows]))
        if self.fraction_in_state:
            set_offline_fraction(self, float(state["offline_fraction"]))


class UniformMixedReplayBuffer(MixedReplayBuffer):
    """torchrl's offline/online buffer sampled uniformly over the union of both, as FQL's single replay buffer (the
    offline dataset plus every online transition) is without ``balanced_sampling``.

    torchrl's draws a fixed share of each batch from each part; here the share follows the sizes (a row is offline with
    probability ``N_offline / (N_offline + N_online)``), written by hand because torchrl 0.15 has no such mode. The
    parts stay separate so that a checkpoint holds the online part only.

    Offline rows are gathered by :class:`Gather` from the offline storage's one contiguous TensorDict, with indices
    drawn on its device by the same ``torch.randint`` call as torchrl's ``RandomSampler`` (the same rows, cheaper).
    """

    fraction_in_state = False

    def __init__(self, offline_dataset, *, online_storage, batch_size: int | None = None) -> None:
        super().__init__(offline_dataset, online_storage=online_storage, batch_size=batch_size)  # no fraction: unused
        self.batch_size = batch_size
        self.offline_rows = Gather(offline_dataset.storage.get(slice(None)))

    def sample(self, batch_size: int | None = None):
        batch_size = batch_size or self.batch_size
        n_offline, n_online = len(self.offline_buffer), len(self.online_buffer)
        if not n_online:  # torchrl's RandomSampler draws exactly this
            return self.offline_rows(torch.randint(0, n_offline, (batch_size,), device=self.offline_rows.device))
        index = torch.randint(n_offline + n_online, (batch_size,))
        online = index >= n_offline
        return torch.cat([self.offline_rows(index[~online].to(self.offline_rows.device)),
                          self.online_buffer[index[online] - n_offline]])

    @property
    def offline_fraction(self) -> float:
        """The expected share of offline rows in a batch now."""
        return len(self.offline_buffer) / len(self)


class Gather:
    """Rows of a TensorDict by index, one ``index_select`` per key.

    TensorDict's own indexing (what torchrl's storages call) goes through ``aten::index`` and builds its result key by
    key with checks, at several times the cost (``benchmarks/speed.py --profile`` times sampling). Written by hand:
    neither torchrl nor tensordict has a gather of this cost.
    """

    def __init__(self, data: TensorDict) -> None:
        self.data = data
        self.device = data.device

    def __call__(self, index: torch.Tensor) -> TensorDict:
        size = torch.Size([index.shape[0]])

        def take(td):
            return TensorDict({key: take(value) if is_tensor_collection(value) else value.index_select(0, index)
                               for key, value in td.items()}, batch_size=size, device=self.device)

        return take(self.data)


def make_replay_buffer(dataset: OfflineDataset, *, online_capacity: int, balanced: bool,
                       device: str | torch.device = "cpu") -> MixedReplayBuffer:
    """The dataset (sampled uniformly with replacement) and room for ``online_capacity`` online transitions. The offline
    rows keep the keys an environment step also has (``episode`` dropped), so the two concatenate into one batch."""
    data = dataset.data.exclude("episode").to(device)  # the dataset's own tensors where it already is on the device
    offline = ReplayBuffer(storage=TensorStorage(data, device=device), sampler=RandomSampler())
    online = LazyTensorStorage(max(online_capacity, 1), device=device)
    if balanced:
        return MixedReplayBuffer(offline, online_storage=online, offline_fraction=0.5)
    return UniformMixedReplayBuffer(offline, online_storage=online)


def collector_factory(dataset: OfflineDataset, policy, *, device: str | torch.device = "cpu"):
    """A factory of the online collector, one frame per batch, for ``OfflineToOnlineTrainer`` (which calls it when the
    online phase starts, or when a checkpoint taken during it is restored). ``policy`` is the training ``OneStepPolicy``
    itself, so its weights are the trainer's at every step.

    The environment's seed is drawn from torch's global RNG when the collector is made: a fresh run and a run resumed at
    the offline/online boundary draw the same one (the restored RNG state); a run resumed during the online phase
    re-creates the environment with another seed and starts a new episode (a simulator's state is not checkpointed).
    """

    def make() -> Collector:
        seed = int(torch.randint(2**31 - 1, ()).item())
        return Collector(
            lambda: make_torchrl_env(dataset, seed=seed)[0],  # acts in [-1, 1], steps in the env's bounds
            policy,
            frames_per_batch=1,
            total_frames=-1,  # the trainer stops at trainer.online_steps frames
            policy_device=device,
            env_device="cpu",
            storing_device="cpu",
            auto_register_policy_transforms=False,  # the policy needs no env transform
        )

    return make


__all__ = ["Gather", "MixedReplayBuffer", "UniformMixedReplayBuffer", "make_replay_buffer", "collector_factory"]
