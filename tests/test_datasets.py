"""Datasets: OGBench files generated here, a Minari dataset created here, bad inputs."""
import numpy as np
import pytest
import torch

from helpers import create_minari_dataset
from torchrl_pql.data.datasets import (
    DatasetError,
    denormalize_actions,
    load_dataset,
    load_minari,
    normalize_actions,
)
from torchrl_pql.data.generate import generate_dataset


@pytest.fixture(scope="session")
def ogbench_file(tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "ogbench"
    return generate_dataset("cube-single", out, episodes=2, seed=0, workers=1, progress=False)


def test_generation_is_seeded_and_reproducible(ogbench_file, tmp_path):
    again = generate_dataset("cube-single", tmp_path, episodes=2, seed=0, workers=2, progress=False)
    a, b = np.load(ogbench_file), np.load(again)
    assert sorted(a.files) == ["actions", "observations", "qpos", "qvel", "terminals"]
    for key in a.files:
        assert np.array_equal(a[key], b[key]), key  # same seed, same file, any worker count
    assert a["observations"].shape == (2 * 1001, 28) and a["observations"].dtype == np.float32
    assert a["terminals"].dtype == bool and a["terminals"].sum() == 2
    assert np.abs(a["actions"]).max() <= 1
    val = np.load(str(ogbench_file).replace(".npz", "-val.npz"))
    assert val["observations"].shape[0] == 1001
    other = generate_dataset("cube-single", tmp_path / "s1", episodes=2, seed=1, workers=1, progress=False)
    assert not np.array_equal(np.load(other)["actions"], a["actions"])


def test_ogbench_loads_with_relabelled_rewards(ogbench_file):
    data = load_dataset(str(ogbench_file))
    assert data.name == "ogbench:cube-single-play-singletask-task2-v0" and data.kind == "ogbench"
    td = data.data
    assert td.shape[0] == 2 * 1000  # OGBench drops each episode's last observation
    assert td["next", "reward"].dtype == torch.float32 and td["next", "reward"].shape == (2000, 1)
    assert set(td["next", "reward"].unique().tolist()) <= {-1.0, 0.0}
    # OGBench's mask: terminated exactly where the task succeeds (reward 0).
    assert torch.equal(td["next", "terminated"], td["next", "reward"] == 0)
    assert td["next", "done"].sum() >= 2
    assert td["action"].abs().max() <= 1 - 1e-5
    assert torch.equal(td["observation"][1:1000], td["next", "observation"][:999])
    assert "transitions  2,000" in data.summary() and "episodes     2" in data.summary()
    buffer = data.replay_buffer(64)
    batch = buffer.sample()
    assert batch.shape == (64,) and ("next", "terminated") in batch.keys(True)


def test_ogbench_named_dataset_and_task(ogbench_file, tmp_path):
    target = tmp_path / "ogbench" / "cube-single-play-v0.npz"
    target.parent.mkdir()
    target.symlink_to(ogbench_file)
    (tmp_path / "ogbench" / "cube-single-play-v0-val.npz").symlink_to(str(ogbench_file).replace(".npz", "-val.npz"))
    data = load_dataset("ogbench:cube-single-play-singletask-task1-v0", data_dir=tmp_path)
    assert data.name.endswith("task1-v0")
    assert load_dataset("ogbench:cube-single-play-singletask-v0", data_dir=tmp_path, task=4).name.endswith("task4-v0")
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset("ogbench:puzzle-3x3-play-singletask-v0", data_dir=tmp_path)
    with pytest.raises(DatasetError, match="not an OGBench manipulation single-task name"):
        load_dataset("ogbench:cube-single-play-v0", data_dir=tmp_path)
    with pytest.raises(DatasetError, match="unknown dataset"):
        load_dataset("hopper-medium", data_dir=tmp_path)


def test_action_mapping_both_ways():
    low, high = np.array([-2.0, 0.0]), np.array([2.0, 10.0])
    action = np.array([[-2.0, 0.0], [0.0, 5.0], [1.0, 10.0]])
    unit = normalize_actions(action, low, high)
    assert np.allclose(unit, [[-1, -1], [0, 0], [0.5, 1]])
    assert np.allclose(denormalize_actions(unit, low, high), action)
    from tensordict import TensorDict
    from torchrl.modules import OneStepPolicy

    from torchrl_pql.evaluate import EvalPolicy, action_scaling

    scaling = action_scaling(low, high)  # what the evaluation environment applies to the policy's action
    for row_unit, row_env in zip(unit, action):  # a one-step policy that always outputs row_unit
        network = torch.nn.Linear(4 + 2, 2)
        torch.nn.init.zeros_(network.weight)
        network.bias.data = torch.tensor(row_unit, dtype=torch.float32)
        out = EvalPolicy(OneStepPolicy(network, 2, in_keys=["observation"]))(TensorDict(observation=torch.zeros(4)))
        torch.testing.assert_close(scaling.inv(out)["action"], torch.tensor(row_env, dtype=torch.float32))


def _write_bad(path, **changes):
    data = dict(np.load(path))
    data.update(changes)
    for key in [k for k, v in changes.items() if v is None]:
        del data[key]
    return data


@pytest.mark.parametrize(
    "change,match",
    [
        (lambda d: d.pop("actions"), r"missing key\(s\) \['actions'\]"),
        (lambda d: d.__setitem__("observations", np.where(np.arange(len(d["observations"]))[:, None] == 7, np.nan, d["observations"])), r"'observations' has 28 non-finite values.*rows \[7\]"),
        (lambda d: d.__setitem__("actions", d["actions"][:-5]), "mismatched lengths"),
        (lambda d: d.__setitem__("actions", d["actions"] * 3), "outside the action space"),
        (lambda d: [d.__setitem__(k, v[:0]) for k, v in list(d.items())], "empty"),
    ],
)
def test_bad_ogbench_files_are_named(ogbench_file, tmp_path, change, match):
    data = dict(np.load(ogbench_file))
    change(data)
    path = tmp_path / "cube-single-bad.npz"
    np.savez(path, **data)
    np.savez(tmp_path / "cube-single-bad-val.npz", **dict(np.load(str(ogbench_file).replace(".npz", "-val.npz"))))
    with pytest.raises(DatasetError, match=match) as info:
        load_dataset(str(path))
    assert "cube-single-bad.npz" in str(info.value) or "empty" in str(info.value)


def test_truncated_ogbench_file(ogbench_file, tmp_path):
    path = tmp_path / "cube-single-cut.npz"
    path.write_bytes(ogbench_file.read_bytes()[:5000])
    with pytest.raises(DatasetError, match="cube-single-cut.npz.*truncated or corrupt"):
        load_dataset(str(path))


@pytest.fixture(scope="session")
def minari_dataset(tmp_path_factory):
    """A Minari dataset created here with minari.DataCollector (action bounds [-2, 2])."""
    root = tmp_path_factory.mktemp("minari")
    dataset = create_minari_dataset(root / "datasets", "pqltest/pendulum/random-v0", episodes=3, steps=40)
    return dataset, root


def test_torchrl_015_minari_bug_is_real(minari_dataset, tmp_path):
    """The bug our loader repairs: torchrl 0.15's MinariExperienceReplay stores zeros."""
    from torchrl.data.datasets import MinariExperienceReplay

    replay = MinariExperienceReplay(
        "pqltest/pendulum/random-v0", batch_size=1, root=str(tmp_path), load_from_local_minari=True
    )
    assert len(replay) == 120
    assert (replay[:]["observation"] == 0).all() and (replay[:]["action"] == 0).all()


def test_minari_round_trip_through_torchrl(minari_dataset):
    dataset, root = minari_dataset
    data = load_minari("pqltest/pendulum/random-v0", root=root / "torchrl", download=False)
    td = data.data
    episodes = sorted(dataset.iterate_episodes(), key=lambda e: e.id)
    obs = np.concatenate([e.observations[:-1] for e in episodes])
    next_obs = np.concatenate([e.observations[1:] for e in episodes])
    actions = np.concatenate([e.actions for e in episodes])
    rewards = np.concatenate([e.rewards for e in episodes])
    # torchrl 0.15 alone returns zeros here; the loader detects and repairs it.
    assert np.abs(obs).sum() > 0
    assert np.array_equal(td["observation"].numpy(), obs)
    assert np.array_equal(td["next", "observation"].numpy(), next_obs)
    np.testing.assert_allclose(td["action"].numpy() * 2, actions, rtol=1e-6, atol=1e-6)  # [-2, 2] -> [-1, 1]
    np.testing.assert_allclose(td["next", "reward"].squeeze(-1).numpy(), rewards.astype(np.float32))
    assert td["next", "reward"].dtype == torch.float32
    ends = np.cumsum([len(e.actions) for e in episodes]) - 1
    assert np.array_equal(np.nonzero(td["next", "done"].squeeze(-1).numpy())[0], ends)
    assert np.array_equal(td["episode"].numpy(), np.repeat([e.id for e in episodes], [len(e.actions) for e in episodes]))
    assert data.summary().splitlines()[0] == "dataset      minari:pqltest/pendulum/random-v0"
    # Through the dataset string too.
    assert load_dataset("minari:pqltest/pendulum/random-v0", data_dir=root / "torchrl", download=False).data.shape[0] == 120


def test_unknown_minari_id_is_named(minari_dataset, tmp_path):
    with pytest.raises(DatasetError, match="minari:nobody/nothing-v0"):
        load_minari("nobody/nothing-v0", root=tmp_path, download=False)


def test_data_dir_flag_and_environment_variable(monkeypatch, tmp_path):
    from torchrl_pql.data.datasets import default_data_dir

    monkeypatch.setenv("TORCHRL_PQL_DATA", str(tmp_path / "pql"))
    assert default_data_dir() == tmp_path / "pql"
    monkeypatch.delenv("TORCHRL_PQL_DATA")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    assert default_data_dir() == tmp_path / "cache" / "torchrl_pql"
