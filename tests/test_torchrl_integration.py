"""PQLLoss inside TorchRL's own machinery: replay buffers, FQLTrainer, Hydra configs."""
import pytest
import torch
from helpers import ACT, CUBE, FIXTURES, OBS, make_batch
from hydra import compose, initialize
from hydra.utils import instantiate
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.objectives import SoftUpdate
from torchrl.trainers.algorithms import FQLTrainer

from torchrl_pql import PQLLoss, make_pql_networks
from torchrl_pql.config import PQLLossConfig, make_pql_loss


def make_buffer(n=256):
    buffer = ReplayBuffer(storage=LazyTensorStorage(n), batch_size=32)
    buffer.extend(make_batch(batch=n))
    return buffer


def test_plain_torchrl_loop():
    torch.manual_seed(0)
    loss = PQLLoss(*make_pql_networks(OBS, ACT, hidden_sizes=[32, 32]))
    loss.make_value_estimator(gamma=0.99)
    updater = SoftUpdate(loss, tau=0.005)
    optim = torch.optim.Adam(loss.parameters(), 1e-3)
    buffer = make_buffer()
    held_out, targets = make_batch(batch=64, seed=1), loss.target_qvalue_network_params.clone()

    def flow_loss():  # the same draws each time, on the same batch
        with torch.no_grad(), torch.random.fork_rng():
            torch.manual_seed(123)
            return loss.flow_loss(held_out.clone()).item()

    before = flow_loss()
    for _ in range(100):
        out = loss(buffer.sample())
        total = sum(out[k] for k in loss.out_keys)
        assert torch.isfinite(total)
        optim.zero_grad()
        total.backward()
        optim.step()
        updater.step()
    assert flow_loss() < 0.95 * before  # it learns (random data: the floor is high; without steps it is equal)
    assert not (loss.target_qvalue_network_params == targets).all()  # targets track the critics


TERMS = ("loss_flow", "loss_pde", "loss_actor", "loss_qvalue")  # PQL's objective: the sum of all four


def train_by_hand(loss, buffer, steps, terms=TERMS, tau=0.005, lr=1e-3):
    """The loop FQLTrainer stands for, written out: per step one batch, the sum of ``terms``,
    backward, an Adam step, one soft update of the targets. Returns the last step's outputs."""
    optim = torch.optim.Adam(loss.parameters(), lr)
    updater = SoftUpdate(loss, tau=tau)
    for _ in range(steps):
        out = loss(buffer.sample())
        optim.zero_grad()
        sum(out[k] for k in terms).backward()
        optim.step()
        updater.step()
    return out


def assert_same_run(trainer, loss, last, other):
    """FQLTrainer's run (its loss and last metrics) is the hand loop's (``other`` and ``last``), exactly."""
    theirs = other.state_dict()
    for key, value in loss.state_dict().items():
        assert torch.equal(value, theirs[key]), key
    for key in (*TERMS, "jacobian_norm_sq", "time_weight"):
        assert torch.equal(trainer.metrics[key], last[key]), key


def pql_loss():
    torch.manual_seed(0)
    loss = PQLLoss(*make_pql_networks(OBS, ACT, hidden_sizes=[32, 32]))
    loss.make_value_estimator(gamma=0.99)
    return loss


def test_fql_trainer_runs_pql_unchanged():
    # FQLTrainer takes PQLLoss as it is: the same weights, bit for bit, as the hand-written loop
    # over the same batches (loss_pde included in the sum; without it the weights differ).
    loss, buffer = pql_loss(), make_buffer()
    trainer = FQLTrainer(
        loss_module=loss,
        optimizer=torch.optim.Adam(loss.parameters(), 1e-3),
        replay_buffer=buffer,
        target_net_updater=SoftUpdate(loss, tau=0.005),
        offline_steps=5,
        batch_size=32,
        clip_grad_norm=False,  # the README's quick start
        auto_log_optim_steps=False,
    )
    torch.manual_seed(11)
    trainer.train()
    assert trainer.completed_steps == 5
    hand = pql_loss()
    torch.manual_seed(11)
    assert_same_run(trainer, loss, train_by_hand(hand, buffer, 5), hand)
    without_pde = pql_loss()
    torch.manual_seed(11)
    train_by_hand(without_pde, buffer, 5, terms=("loss_flow", "loss_actor", "loss_qvalue"))
    flow_key = "flow_policy_params.module.velocity_network.0.weight"
    assert not torch.equal(without_pde.state_dict()[flow_key], loss.state_dict()[flow_key])


def test_hydra_config_is_registered():
    with initialize(version_base=None, config_path=None):
        cfg = compose(overrides=["+loss=pql", "loss.variant=divergence", "loss.jacobian_regularizer.weight=0.02", "loss.gamma=0.9"])
    assert cfg.loss.variant == "divergence"
    flow, actor, critics = make_pql_networks(OBS, ACT, hidden_sizes=[16])
    loss = instantiate(cfg.loss, flow_policy=flow, actor_network=actor, qvalue_network=critics)
    assert isinstance(loss, PQLLoss)
    assert loss.jacobian_regularizer.penalty == "divergence" and loss.jacobian_regularizer.weight == 0.02
    assert loss.value_estimator.gamma == 0.9
    assert torch.isfinite(loss(make_batch())["loss_pde"])


def test_config_defaults_are_the_papers():
    cfg = PQLLossConfig()
    assert (cfg.variant, cfg.jacobian_regularizer.weight, cfg.time_sampler.alpha, cfg.time_sampler.weighting) == ("pql", 0.015, 3.0, "paper")
    flow, actor, critics = make_pql_networks(OBS, ACT, hidden_sizes=[8])
    loss = make_pql_loss(flow_policy=flow, actor_network=actor, qvalue_network=critics)
    assert loss.time_sampler.alpha == 3.0 and loss.time_sampler.weighting == "paper"
    assert loss.jacobian_regularizer.weight == 0.015 and loss.jacobian_regularizer.time == "uniform"


@pytest.mark.slow
def test_torchrl_registry_and_fql_trainer_train_pql(tmp_path):
    # What any TorchRL user writes: the dataset from torchrl's registry, torchrl's modules and
    # FQLTrainer; of torchrl_pql only the import (which registers "ogbench") and PQLLoss.
    import shutil

    from tensordict.nn import TensorDictModule
    from torchrl.data.datasets import load_dataset
    from torchrl.modules import MLP, FlowMatchingPolicy, OneStepPolicy

    import torchrl_pql

    for suffix in ("", "-val"):  # the committed 2-episode file, under the official name, as OGBench's downloader saves it
        shutil.copy(FIXTURES / CUBE.replace(".npz", f"{suffix}.npz"), tmp_path / f"cube-single-play-v0{suffix}.npz")

    buffer = load_dataset("ogbench:cube-single-play-singletask-task2-v0", batch_size=32, root=tmp_path)
    assert isinstance(buffer, torchrl_pql.OGBenchExperienceReplay) and len(buffer) == 100
    # the buffer's storage is the loaded transitions, not a second copy of them
    assert buffer[:]["observation"].data_ptr() == buffer.offline.data["observation"].data_ptr()
    batch = buffer.sample()
    obs, act = batch["observation"].shape[-1], batch["action"].shape[-1]
    assert batch["action"].abs().max() < 1 and batch["next", "reward"].shape == (32, 1)

    def networks():
        torch.manual_seed(0)
        flow = FlowMatchingPolicy(MLP(in_features=obs + act + 1, out_features=act, num_cells=[32, 32]), act, 10,
                                  in_keys=["observation"], out_keys=["action"])
        actor = OneStepPolicy(MLP(in_features=obs + act, out_features=act, num_cells=[32, 32]), act,
                              in_keys=["observation"], out_keys=["action"])
        critics = [TensorDictModule(MLP(in_features=obs + act, out_features=1, num_cells=[32, 32]),
                                    in_keys=["observation", "action"], out_keys=["state_action_value"])
                   for _ in range(2)]
        loss = torchrl_pql.PQLLoss(flow, actor, critics)
        loss.make_value_estimator(gamma=0.99)
        return loss

    loss = networks()
    trainer = FQLTrainer(
        loss_module=loss, optimizer=torch.optim.Adam(loss.parameters(), 3e-4), replay_buffer=buffer,
        target_net_updater=SoftUpdate(loss, tau=0.005), offline_steps=5, batch_size=32,
    )
    torch.manual_seed(1)
    trainer.train()
    assert trainer.completed_steps == 5
    # what it trained is the hand-written loop's on the same registry buffer's batches (its
    # clip_grad_norm=True clips nothing without a clip_norm)
    hand = networks()
    torch.manual_seed(1)
    assert_same_run(trainer, loss, train_by_hand(hand, buffer, 5, lr=3e-4), hand)
