"""Online fine-tuning after the offline phase (torchrl_pql/online.py): a torchrl Collector on the
dataset's environment, OfflineToOnlineTrainer, the offline/online replay buffer, resume across
the boundary. On cube-single from the committed tiny dataset (tests/fixtures/data)."""
import os
import signal

import pytest
import torch
from helpers import CUBE, copy_fixtures
from test_trainer import checkpoint_files, config
from torchrl.checkpoint import Checkpoint

from torchrl_pql.data import load_dataset
from torchrl_pql.online import make_replay_buffer
from torchrl_pql.trainer import Interrupted, make_trainer, train


@pytest.fixture(scope="module")
def cube(tmp_path_factory):
    """2 cube-single play episodes cut to 50 steps each (100 transitions), OGBench's task 2."""
    return load_dataset(str(copy_fixtures(tmp_path_factory, CUBE, CUBE.replace(".npz", "-val.npz")) / CUBE))


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread (as trainer.threads=1 sets in train()), also for make_trainer; restored after."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def online_config(run_dir, **kw):
    return config(run_dir, threads=1, **kw)


def rows_of(data) -> set:
    return {row.numpy().tobytes() for row in data["observation"]}


def spy_on_loss_batches(trainer) -> list:
    """The observations of every batch the loss is given (by the trainer's update step), in step order."""
    stepper = trainer.optimization_stepper
    batches, step = [], stepper.step

    def spy(trainer, batch):
        batches.append(batch["observation"].clone())
        return step(trainer, batch)

    stepper.step = spy
    return batches


def saved_online_rows(run_dir, dataset, cfg):
    """The online transitions in the newest checkpoint of a run."""
    buffer = make_replay_buffer(dataset, online_capacity=cfg.trainer.online_steps, balanced=False)
    Checkpoint(replay_buffer=buffer).load(checkpoint_files(run_dir)[0], components=["replay_buffer"])
    return buffer.online_buffer[: len(buffer.online_buffer)]


@pytest.mark.slow
def test_online_transitions_reach_the_buffer_and_the_loss(cube, tmp_path):
    torch.manual_seed(0)
    trainer = make_trainer(online_config(tmp_path, steps=20, online_steps=300, log_interval=20, alpha=300.0), cube)
    batches = spy_on_loss_batches(trainer)
    trainer.train()

    online = trainer.replay_buffer.online_buffer[:]
    assert len(online) == 300 and trainer.collected_frames == 300 and trainer.completed_steps == 320
    offline = trainer.replay_buffer.offline_buffer[:]
    assert set(online.keys(True, True)) == set(offline.keys(True, True))  # same transition layout
    assert online["action"].abs().max() <= 1  # the one-step policy's clipped action, in the data's units
    # OGBench's single-task reward and termination, as in the offline data: -1 until the cube is placed
    assert set(online["next", "reward"].unique().tolist()) <= {-1.0, 0.0}
    assert torch.equal(online["next", "terminated"], online["next", "reward"] == 0)
    # one episode after another: within an episode each observation is the previous step's next one;
    # the first ends at the environment's 200-step limit
    done = online["next", "done"].flatten()
    assert done.nonzero().flatten().tolist() == [199]
    assert torch.equal(online["observation"][1:][~done[:-1]], online["next", "observation"][:-1][~done[:-1]])

    online_rows = rows_of(online)
    seen = [sum(row.numpy().tobytes() in online_rows for row in batch) for batch in batches]
    assert len(seen) == 320 and sum(seen[:20]) == 0  # offline steps sample the dataset only
    # uniform over 100 offline + k online rows: batch k has 32 k / (100 + k) online rows on average
    expected = sum(32 * k / (100 + k) for k in range(1, 301))
    assert 0.75 * expected < sum(seen[20:]) < 1.25 * expected
    assert trainer.train_log.history["train"][-1]["online_frames"] == 300


def test_balanced_sampling_takes_half_of_each_batch_online_then_anneals(cube, tmp_path):
    for anneal, expected in [(0, [16] * 12), (6, [16, 13, 11, 8, 5, 3] + [0] * 6)]:
        trainer = make_trainer(online_config(tmp_path / str(anneal), steps=5, online_steps=12, balanced_sampling=True,
                                             anneal_steps=anneal), cube)
        batches = spy_on_loss_batches(trainer)
        trainer.train()
        online_rows = rows_of(trainer.replay_buffer.online_buffer[:])
        offline_counts = [32 - sum(row.numpy().tobytes() in online_rows for row in batch) for batch in batches[5:]]
        # torchrl's OfflineToOnlineReplayBuffer: round(fraction * 32) offline rows; its anneal hook lowers the
        # fraction after each collected step
        assert offline_counts == expected, anneal


def test_resume_at_the_boundary_reproduces_the_uninterrupted_run(cube, tmp_path):
    full = train(online_config(tmp_path / "full", steps=10, online_steps=20), cube)
    train(online_config(tmp_path / "split", steps=10), cube)  # offline only, then resumed into the online phase
    resumed = train(online_config(tmp_path / "split", steps=10, online_steps=20), cube, resume=True)
    assert [r["step"] for r in resumed["train"]] == list(range(1, 31))
    for a, b in zip(full["train"], resumed["train"]):
        for key in ("loss_flow", "loss_pde", "loss_actor", "loss_qvalue", "grad_norm"):
            assert a[key] == b[key], (a["step"], key)
    assert resumed["train"][-1]["online_frames"] == 20


def test_a_signal_during_the_online_phase_checkpoints_and_resume_continues_there(cube, tmp_path, monkeypatch):
    import torchrl_pql.hooks as hooks

    log = hooks.TrainLog.__call__

    def interrupt_at_step_25(self, step, losses):
        log(self, step, losses)
        if step == 25:  # what Ctrl-C does; stop_on_signal handles it (without its handler it would stop pytest)
            assert signal.getsignal(signal.SIGINT) not in (signal.default_int_handler, signal.SIG_DFL)
            os.kill(os.getpid(), signal.SIGINT)

    cfg = online_config(tmp_path, steps=10, online_steps=30, checkpoint_interval=100)
    with monkeypatch.context() as patch:
        patch.setattr(hooks.TrainLog, "__call__", interrupt_at_step_25)
        with pytest.raises(Interrupted, match="SIGINT at step 25"):
            train(cfg, cube)
    assert checkpoint_files(tmp_path)[0].name == "checkpoint-000000000025"
    before = saved_online_rows(tmp_path, cube, cfg)
    assert len(before) == 15

    messages = []
    resumed = train(cfg, cube, resume=True, log=messages.append)
    assert any("resumed" in m and "at step 25" in m for m in messages)
    assert [r["step"] for r in resumed["train"]] == list(range(1, 41))
    assert resumed["train"][-1]["online_frames"] == 30
    after = saved_online_rows(tmp_path, cube, cfg)
    assert len(after) == 30
    assert all(torch.equal(before[k], after[:15][k]) for k in before.keys(True, True))  # restored, not collected again
    # the collector's environment was re-created: row 15 starts a new episode, rows 16-29 continue it
    assert not torch.equal(after["observation"][15], after["next", "observation"][14])
    assert torch.equal(after["observation"][16:], after["next", "observation"][15:-1])


def test_a_longer_online_phase_on_resume_keeps_every_transition_where_torchrls_hook_drops_them(cube, tmp_path):
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, OfflineToOnlineReplayBuffer, ReplayBuffer
    from torchrl.trainers.algorithms.offline_to_online import OfflineToOnlineReplayBufferHook

    # torchrl alone: the hook's state restores the saved storage's capacity, and rows past it are lost
    data = TensorDict({"observation": torch.arange(20.0).unsqueeze(-1)}, [20])
    offline = ReplayBuffer(storage=LazyTensorStorage(20))
    offline.extend(data)

    def hook(capacity):
        return OfflineToOnlineReplayBufferHook(OfflineToOnlineReplayBuffer(offline, online_storage=LazyTensorStorage(capacity)))

    first = hook(5)
    first.extend(data[:5])
    Checkpoint(replay_buffer=first).save(tmp_path / "torchrl")
    longer = hook(10)
    Checkpoint(replay_buffer=longer).load(tmp_path / "torchrl", components=["replay_buffer"])
    longer.extend(data[5:10])
    assert longer.replay_buffer.online_buffer[:].shape[0] == 5  # 10 transitions added, 5 kept

    # ours: 20 online steps, then resumed for 30
    cfg = online_config(tmp_path / "ours", steps=5, online_steps=20)
    train(cfg, cube)
    first_rows = saved_online_rows(tmp_path / "ours", cube, cfg)
    cfg.trainer.online_steps = 30
    train(cfg, cube, resume=True)
    rows = saved_online_rows(tmp_path / "ours", cube, cfg)
    assert len(rows) == 30 and torch.equal(rows["observation"][:20], first_rows["observation"])
    cfg.trainer.online_steps = 10
    with pytest.raises(ValueError, match="trainer.online_steps is smaller than the 30 online transitions"):
        train(cfg, cube, resume=True)


def test_online_settings_are_checked_before_training(tmp_path):
    from helpers import synthetic_dataset

    with pytest.raises(ValueError, match="trainer.online_steps must be >= 0"):
        train(online_config(tmp_path, online_steps=-1), synthetic_dataset())
    with pytest.raises(ValueError, match="data.anneal_steps .* set data.balanced_sampling=true"):
        train(online_config(tmp_path, online_steps=10, anneal_steps=5), synthetic_dataset())
    with pytest.raises(RuntimeError, match="no environment"):  # before the offline phase, not after it
        train(online_config(tmp_path / "noenv", online_steps=10), synthetic_dataset())
    assert not checkpoint_files(tmp_path / "noenv")


def test_a_minari_datasets_recovered_environment_acts_in_its_own_bounds(tmp_path, monkeypatch):
    import math

    from helpers import create_minari_dataset

    from torchrl_pql.data.minari import load_minari
    from torchrl_pql.evaluate import make_torchrl_env

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))  # create_minari_dataset sets it too
    create_minari_dataset(tmp_path / "datasets", "pqltest/pendulum/online-v0", episodes=2, steps=30)
    pendulum = load_minari("pqltest/pendulum/online-v0", root=tmp_path / "torchrl", download=False)  # actions in [-2, 2]
    env, _ = make_torchrl_env(pendulum, seed=0)  # the online collector's environment
    td = env.reset()
    cos, sin, speed = td["observation"].tolist()
    td["action"] = torch.ones(1)  # the policy's +1 is Pendulum's +2 torque (torchrl's ActionScaling)
    reward = env.step(td)["next", "reward"].item()
    angle = math.atan2(sin, cos)
    assert abs(reward + angle**2 + 0.1 * speed**2 + 0.001 * 2**2) < 1e-4  # Pendulum-v1's reward of torque 2
    env.close()

    trainer = make_trainer(online_config(tmp_path / "run", steps=3, online_steps=20), pendulum)
    trainer.train()
    online = trainer.replay_buffer.online_buffer[:]
    assert len(online) == 20 and online["action"].abs().max() <= 1  # stored in the data's [-1, 1] units


def test_online_exploration_is_the_one_step_policys_own_fresh_noise(cube, tmp_path):
    torch.manual_seed(0)
    trainer = make_trainer(online_config(tmp_path, steps=4, online_steps=60, log_interval=4, alpha=300.0), cube)
    module = trainer.loss_module.actor_network.module  # torchrl's OneStepModel: network(cat(observation, noise))
    forward, acted = module.network.forward, []

    def spy(inputs):
        out = forward(inputs)
        if inputs.shape[:-1].numel() == 1:  # the collector's step (training batches have 32 rows)
            acted.append((inputs.detach().reshape(-1)[-cube.action_dim:].clone(), out.detach().reshape(-1).clamp(-1, 1)))
        return out

    module.network.forward = spy
    trainer.train()
    online = trainer.replay_buffer.online_buffer[:]
    noise, actions = (torch.stack(column) for column in zip(*acted))
    # the collector runs the policy once when it is built (to read its outputs' specs), then once per step
    assert noise.shape == actions.shape == (61, cube.action_dim)
    noise, actions = noise[1:], actions[1:]
    assert torch.equal(online["action"], actions)  # what the environment received is the policy's output for that noise
    assert len({row.numpy().tobytes() for row in noise}) == 60  # fresh noise each step, N(0, I)
    assert abs(noise.mean().item()) < 0.3 and 0.8 < noise.std().item() < 1.2
    module.network.forward = forward
    with torch.no_grad():  # the noise matters: the same observations with no noise act otherwise
        still = module(online["observation"], torch.zeros_like(noise))
    assert (still - actions).abs().max() > 1e-3
