"""Datasets: the committed OGBench, Minari and D4RL fixtures (tests/fixtures/data), a Pendulum
Minari dataset created here, bad inputs."""
import numpy as np
import pytest
import torch
from helpers import CUBE, FIXTURES, MINARI_FIXTURES, copy_fixtures, create_minari_dataset, read_hdf5

from torchrl_pql.data import DatasetError, load_dataset
from torchrl_pql.data.common import normalize_actions
from torchrl_pql.data.d4rl import unflagged_ends
from torchrl_pql.data.generate import generate_dataset
from torchrl_pql.data.minari import load_minari


@pytest.fixture(scope="module")
def ogbench_file(tmp_path_factory):
    """The committed cube-single file (OGBench's play procedure, 2 episodes cut to their first 51
    rows: 100 transitions) and its -val.npz, copied here."""
    return copy_fixtures(tmp_path_factory, CUBE, CUBE.replace(".npz", "-val.npz")) / CUBE


@pytest.mark.slow
def test_generation_is_seeded_and_reproducible(tmp_path):
    made = generate_dataset("cube-single", tmp_path / "w1", episodes=2, seed=0, workers=1, progress=False)
    again = generate_dataset("cube-single", tmp_path / "w2", episodes=2, seed=0, workers=2, progress=False)
    a, b = np.load(made), np.load(again)
    assert sorted(a.files) == ["actions", "observations", "qpos", "qvel", "terminals"]
    for key in a.files:
        assert np.array_equal(a[key], b[key]), key  # same seed, same file, any worker count
    assert a["observations"].shape == (2 * 1001, 28) and a["observations"].dtype == np.float32
    assert a["terminals"].dtype == bool and a["terminals"].sum() == 2
    assert np.abs(a["actions"]).max() <= 1
    val = np.load(str(made).replace(".npz", "-val.npz"))
    assert val["observations"].shape[0] == 1001
    import random

    np.random.seed(7), random.seed(7)
    expected = np.random.rand(), random.random()
    np.random.seed(7), random.seed(7)
    other = generate_dataset("cube-single", tmp_path / "s1", episodes=2, seed=1, workers=1, progress=False)
    assert not np.array_equal(np.load(other)["actions"], a["actions"])
    assert (np.random.rand(), random.random()) == expected  # in-process, the global generators are left as found


@pytest.mark.slow
def test_the_committed_fixtures_are_what_their_procedures_make(tmp_path):
    """Every file of tests/fixtures/data is what helpers.write_fixtures makes now (OGBench's
    procedure, the real environments): the same files, holding the same arrays (HDF5 files as
    read back, datasets and attributes, not as bytes). Floats agree to 1e-6 relative: MuJoCo's
    float64 state differs in its last bits from one CPU to another (3e-11 in cube-single's qvel
    between an AVX2 and an AVX-512 machine), while MuJoCo 4.2 moved cube-single's observations by
    up to 0.09 from 4.1's (setup.cfg pins the minor release)."""
    import json

    from helpers import write_fixtures

    def read(path):
        if path.suffix == ".npz":
            with np.load(path) as file:
                return dict(file)
        return read_hdf5(path) if path.suffix == ".hdf5" else json.loads(path.read_text())

    write_fixtures(tmp_path)
    files = sorted(path.relative_to(FIXTURES) for path in FIXTURES.rglob("*") if path.is_file() and path.name != "README.md")
    assert sorted(path.relative_to(tmp_path) for path in tmp_path.rglob("*") if path.is_file()) == files
    for name in files:
        committed, made = read(FIXTURES / name), read(tmp_path / name)
        assert committed.keys() == made.keys(), name
        for key in committed:
            a, b = committed[key], made[key]
            floats = isinstance(a, (float, np.floating, np.ndarray)) and np.asarray(a).dtype.kind == "f" and np.shape(a) == np.shape(b)
            assert np.allclose(a, b, rtol=1e-6, atol=1e-9) if floats else np.array_equal(a, b), (name, key)


def test_ogbench_loads_with_relabelled_rewards(ogbench_file):
    data = load_dataset(str(ogbench_file))
    assert data.name == "ogbench:cube-single-play-singletask-task2-v0" and data.hub == "ogbench"
    td = data.data
    assert td.shape[0] == 2 * 50  # OGBench drops each episode's last observation
    assert td["next", "reward"].dtype == torch.float32 and td["next", "reward"].shape == (100, 1)
    assert set(td["next", "reward"].unique().tolist()) <= {-1.0, 0.0}
    # OGBench's mask: terminated exactly where the task succeeds (reward 0).
    assert torch.equal(td["next", "terminated"], td["next", "reward"] == 0)
    assert td["next", "done"].sum() >= 2
    assert td["action"].abs().max() <= 1 - 1e-5
    assert torch.equal(td["observation"][1:50], td["next", "observation"][:49])
    assert "transitions  100" in data.summary() and "episodes     2" in data.summary()
    buffer = data.replay_buffer(64)
    batch = buffer.sample()
    assert batch.shape == (64,) and ("next", "terminated") in batch.keys(True)


def test_ogbench_relabelling_marks_the_task_successes(ogbench_file, tmp_path):
    """Rows where the cube sits at task 2's target get reward 0 and terminated; all others -1."""
    import shutil

    import ogbench

    env = ogbench.make_env_and_datasets("cube-single-play-singletask-task2-v0", env_only=True)
    env.reset()
    target = env.unwrapped._data.mocap_pos.copy()[0]
    arrays = dict(np.load(ogbench_file))
    rows = np.arange(20, 40)
    arrays["qpos"][rows, 14:17] = target  # the cube's position (OGBench's qpos layout)
    path = tmp_path / ogbench_file.name
    np.savez(path, **arrays)
    shutil.copy(str(ogbench_file).replace(".npz", "-val.npz"), str(path).replace(".npz", "-val.npz"))
    td = load_dataset(str(path)).data
    success = torch.zeros(td.shape[0], dtype=torch.bool)
    success[torch.as_tensor(rows)] = True
    torch.testing.assert_close(td["next", "reward"].squeeze(-1), success.float() - 1)
    assert torch.equal(td["next", "terminated"].squeeze(-1), success)


@pytest.mark.slow
def test_ogbench_named_dataset_and_task(ogbench_file, tmp_path, no_network):
    target = tmp_path / "ogbench" / "cube-single-play-v0.npz"
    target.parent.mkdir()
    target.symlink_to(ogbench_file)
    (tmp_path / "ogbench" / "cube-single-play-v0-val.npz").symlink_to(str(ogbench_file).replace(".npz", "-val.npz"))
    data = load_dataset("ogbench:cube-single-play-singletask-task1-v0", data_dir=tmp_path)
    assert data.name.endswith("task1-v0")
    assert load_dataset("ogbench:cube-single-play-singletask-v0", data_dir=tmp_path, task=4).name.endswith("task4-v0")
    # A dataset name (no `singletask`) means its default task.
    assert load_dataset("ogbench:cube-single-play-v0", data_dir=tmp_path).name == "ogbench:cube-single-play-singletask-task2-v0"
    with pytest.raises(DatasetError, match="not an official OGBench state-based dataset"):
        load_dataset("ogbench:cube-single-play-v1", data_dir=tmp_path)
    with pytest.raises(DatasetError, match="unknown dataset"):
        load_dataset("hopper-medium", data_dir=tmp_path)
    for spec in ("minari:mujoco/hopper/medium-v0", "d4rl:hopper-medium-v2"):  # before anything is read or fetched
        with pytest.raises(DatasetError, match=f"{spec}: task 3 given, but only OGBench datasets have evaluation tasks"):
            load_dataset(spec, data_dir=tmp_path, task=3)


def test_action_mapping_both_ways():
    low, high = np.array([-2.0, 0.0]), np.array([2.0, 10.0])
    action = np.array([[-2.0, 0.0], [0.0, 5.0], [1.0, 10.0]])
    unit = normalize_actions(action, low, high)
    assert np.allclose(unit, [[-1, -1], [0, 0], [0.5, 1]])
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


@pytest.fixture(scope="module")
def minari_made(tmp_path_factory):
    """A Minari dataset created here with minari.DataCollector (action bounds [-2, 2])."""
    root = tmp_path_factory.mktemp("minari")
    dataset = create_minari_dataset(root / "datasets", "pqltest/pendulum/random-v0", episodes=3, steps=40)
    return dataset, root


@pytest.fixture
def minari_dataset(minari_made, monkeypatch):
    """The Minari dataset made once, with MINARI_DATASETS_PATH pointing at it for this test only."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(minari_made[1] / "datasets"))
    return minari_made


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
    from torchrl_pql.data import default_data_dir

    monkeypatch.setenv("TORCHRL_PQL_DATA", str(tmp_path / "pql"))
    assert default_data_dir() == tmp_path / "pql"
    monkeypatch.delenv("TORCHRL_PQL_DATA")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    assert default_data_dir() == tmp_path / "cache" / "torchrl_pql"


# ----------------------------------------------------------------------------- OGBench by name


@pytest.mark.parametrize(
    "name,expected",
    [
        ("antmaze-large-navigate-singletask-v0", ("antmaze-large-navigate-v0", "antmaze-large-singletask-task1-v0")),
        ("antmaze-large-navigate-v0", ("antmaze-large-navigate-v0", "antmaze-large-singletask-task1-v0")),
        ("humanoidmaze-giant-stitch-singletask-task3-v0", ("humanoidmaze-giant-stitch-v0", "humanoidmaze-giant-singletask-task3-v0")),
        ("antsoccer-arena-navigate-singletask-v0", ("antsoccer-arena-navigate-v0", "antsoccer-arena-singletask-task4-v0")),
        ("antmaze-teleport-explore-singletask-task5-v0", ("antmaze-teleport-explore-v0", "antmaze-teleport-singletask-task5-v0")),
        ("cube-quadruple-noisy-singletask-v0", ("cube-quadruple-noisy-v0", "cube-quadruple-singletask-task2-v0")),
        ("puzzle-4x6-play-singletask-v0", ("puzzle-4x6-play-v0", "puzzle-4x6-singletask-task2-v0")),
    ],
)
def test_ogbench_names_resolve_like_ogbench(name, expected):
    from torchrl_pql.data.ogbench import parse_ogbench_name

    parsed = parse_ogbench_name(name)
    assert (parsed.dataset, parsed.env_id) == expected


@pytest.mark.parametrize(
    "name,match",
    [
        ("antmaze-giant-explore-singletask-v0", "OGBench has no 'explore' dataset of antmaze-giant"),
        ("visual-cube-single-play-singletask-v0", "not an official OGBench state-based dataset"),
        ("cube-single-play-singletask-task6-v0", "task must be 1 to 5, got 6"),
        ("hopper-medium-v2", r"not an official OGBench state-based dataset .*\(such as ogbench:antmaze"),
        ("cube-singel-play-singletask-task2-v0", r"\(did you mean ogbench:cube-single-play-singletask-task2-v0\?\)$"),
        ("scene-play-singletask-task1", r"\(did you mean ogbench:scene-play-singletask-task1-v0\?\)$"),
    ],
)
def test_bad_ogbench_names_are_one_line(name, match):
    """One readable line: the closest official name (the full name, not its environment), not a list of them."""
    from torchrl_pql.data.ogbench import parse_ogbench_name

    with pytest.raises(DatasetError, match=match) as info:
        parse_ogbench_name(name)
    assert "\n" not in str(info.value) and len(str(info.value)) < 200


@pytest.mark.slow
def test_default_tasks_are_ogbench_s():
    """Our table of default tasks agrees with OGBench's environments (reward_task_id=0)."""
    import ogbench

    from torchrl_pql.data.ogbench import DEFAULT_TASKS, OGBENCH_DATASETS

    assert set(DEFAULT_TASKS) == set(OGBENCH_DATASETS)
    for env_name in ("antmaze-large", "humanoidmaze-medium", "antsoccer-arena", "cube-triple", "scene", "puzzle-3x3", "puzzle-4x5"):
        env = ogbench.make_env_and_datasets(f"{env_name}-{OGBENCH_DATASETS[env_name][0]}-singletask-v0", env_only=True)
        env.reset(seed=0)
        assert env.unwrapped.cur_task_id == DEFAULT_TASKS[env_name], env_name
        env.close()


def test_ogbench_download_offline_is_one_line(tmp_path, no_network):
    with pytest.raises(DatasetError) as info:
        load_dataset("ogbench:antmaze-large-navigate-singletask-v0", data_dir=tmp_path)
    message = str(info.value)
    assert "\n" not in message
    assert "antmaze-large-navigate-v0.npz is missing" in message
    assert "https://rail.eecs.berkeley.edu/datasets/ogbench/antmaze-large-navigate-v0.npz" in message
    assert f"saved as {tmp_path / 'ogbench' / 'antmaze-large-navigate-v0.npz'}" in message
    assert "torchrl-pql generate" not in message  # locomotion data cannot be regenerated
    with pytest.raises(DatasetError, match=f"or make it here with `torchrl-pql generate cube-double --data-dir {tmp_path}`"):
        load_dataset("ogbench:cube-double-play-singletask-task3-v0", data_dir=tmp_path)
    assert not list((tmp_path / "ogbench").glob("*.tmp"))  # no partial download left behind


@pytest.fixture(scope="module")
def antmaze_files(tmp_path_factory):
    """The committed random-action antmaze-large episodes in OGBench format under the official
    name (2 x 30 steps, the -val.npz 1 x 30), copied here; one state of the training file is
    moved onto task 1's goal."""
    import ogbench

    names = ("antmaze-large-navigate-v0.npz", "antmaze-large-navigate-v0-val.npz")
    root = copy_fixtures(tmp_path_factory, *(f"ogbench/{name}" for name in names)) / "ogbench"
    train = dict(np.load(root / names[0]))
    env = ogbench.make_env_and_datasets("antmaze-large-navigate-singletask-task1-v0", env_only=True)
    env.reset(seed=0)
    train["qpos"][10, :2] = env.unwrapped.cur_goal_xy
    np.savez_compressed(root / "antmaze-large-navigate-v0.npz", **train)
    return root, train


def test_ogbench_download_uses_ogbench_s_downloader(antmaze_files, tmp_path, monkeypatch):
    """Without a network: OGBench's downloader, given our files as the server's answer,
    saves them under the data directory and they load by name."""
    import io
    import urllib.request

    root, _ = antmaze_files
    asked = []

    def fake_urlopen(url, *args, **kwargs):
        asked.append(url)
        response = io.BytesIO((root / url.rsplit("/", 1)[1]).read_bytes())
        response.length = len(response.getvalue())
        return response

    monkeypatch.setattr(urllib.request, "urlopen", fake_urlopen)
    data = load_dataset("ogbench:antmaze-large-navigate-singletask-v0", data_dir=tmp_path)
    assert asked == [f"https://rail.eecs.berkeley.edu/datasets/ogbench/antmaze-large-navigate-v0{s}.npz" for s in ("", "-val")]
    assert (tmp_path / "ogbench" / "antmaze-large-navigate-v0-val.npz").exists()
    assert data.name == "ogbench:antmaze-large-navigate-singletask-task1-v0" and data.data.shape[0] == 2 * 29
    load_dataset("ogbench:antmaze-large-navigate-singletask-v0", data_dir=tmp_path)  # cached: no second download
    assert len(asked) == 2
    # Only the -val.npz missing: OGBench's downloader asks for it alone; offline, training goes on without it.
    (tmp_path / "ogbench" / "antmaze-large-navigate-v0-val.npz").unlink()
    load_dataset("ogbench:antmaze-large-navigate-singletask-v0", data_dir=tmp_path)
    assert asked[2:] == ["https://rail.eecs.berkeley.edu/datasets/ogbench/antmaze-large-navigate-v0-val.npz"]
    (tmp_path / "ogbench" / "antmaze-large-navigate-v0-val.npz").unlink()
    monkeypatch.setattr(urllib.request, "urlopen", lambda *a, **k: (_ for _ in ()).throw(OSError("offline")))
    assert "validation   none" in load_dataset("ogbench:antmaze-large-navigate-singletask-v0", data_dir=tmp_path).summary()


def test_antmaze_by_name_relabels_like_ogbench(antmaze_files, tmp_path, no_network):
    import shutil

    root, train = antmaze_files
    shutil.copytree(root, tmp_path / "ogbench")
    data = load_dataset("ogbench:antmaze-large-navigate-singletask-v0", data_dir=tmp_path)
    td = data.data
    assert td.shape[0] == 2 * 29 and data.observation_dim == 29 and data.action_dim == 8
    # Reward and mask of the state before the action (OGBench 1.2): only row 10 is on the goal.
    reward = td["next", "reward"].squeeze(-1)
    assert reward[10] == 0 and (reward[torch.arange(len(reward)) != 10] == -1).all()
    assert torch.equal(td["next", "terminated"].squeeze(-1), reward == 0)
    np.testing.assert_array_equal(td["observation"][:29].numpy(), train["observations"][:29])
    np.testing.assert_array_equal(td["action"][:29].numpy(), np.clip(train["actions"][:29], -1 + 1e-5, 1 - 1e-5))
    assert "validation   29 transitions" in data.summary()


def test_npz_without_val_trains_without_validation(ogbench_file, tmp_path):
    path = tmp_path / "cube-single-noval.npz"
    path.write_bytes(ogbench_file.read_bytes())
    data = load_dataset(str(path))
    assert data.validation is None and data.data.shape[0] == 100
    assert f"validation   none: {tmp_path / 'cube-single-noval-val.npz'} is missing, training without validation data" in data.summary()


# ----------------------------------------------------------------------------- Minari remotes and D4RL families


def test_minari_remote_clients_construct_and_fail_only_on_the_connection(tmp_path, monkeypatch, no_network):
    """Minari's hf and gcs extras are installed: the remote clients construct, and an
    uncached id fails on the connection alone, in one line (no ImportError)."""
    from minari.storage.remotes import get_cloud_storage

    assert type(get_cloud_storage("hf://farama-minari")).__name__ == "HuggingFaceStorage"
    assert type(get_cloud_storage("gcp://minari-datasets")).__name__ == "GCPStorage"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "empty"))
    with pytest.raises(DatasetError) as info:
        load_minari("D4RL/pen/human-v2", root=tmp_path / "torchrl")
    message = str(info.value)
    assert message.startswith("minari:D4RL/pen/human-v2: Minari could not load it (") and "\n" not in message
    assert "ConnectError" in message and "network is unreachable" in message
    assert message.endswith(f"it would be saved in {tmp_path / 'empty' / 'D4RL' / 'pen' / 'human-v2'}")
    assert "ImportError" not in message and "not installed" not in message


# Each family on a committed dataset made with minari.DataCollector on the real environment
# (MINARI_FIXTURES: dataset id and environment).
FAMILIES = {
    "hopper": (*MINARI_FIXTURES["hopper"], 11, None),
    "pen": (*MINARI_FIXTURES["pen"], 45, None),
    "antmaze": (*MINARI_FIXTURES["antmaze"], 109, (("observation",), ("achieved_goal",), ("desired_goal",))),
    # nested: each goal is a dict of the 7 tasks' states (17 numbers), D4RL Kitchen's form
    "kitchen": (*MINARI_FIXTURES["kitchen"], 59 + 2 * 17, (("observation",), *(
        (goal, task) for goal in ("achieved_goal", "desired_goal")
        for task in ("bottom burner", "hinge cabinet", "kettle", "light switch", "microwave", "slide cabinet", "top burner")))),
}


@pytest.fixture(scope="module")
def minari_families_made(minari_made):
    """The committed datasets (3 episodes of 25 steps each), copied beside the Pendulum dataset."""
    import shutil

    import minari
    from helpers import minari_datasets_path

    _, root = minari_made  # the same MINARI_DATASETS_PATH as the Pendulum dataset
    shutil.copytree(FIXTURES / "minari", root / "datasets", dirs_exist_ok=True)
    with minari_datasets_path(root / "datasets"):
        return {family: minari.load_dataset(dataset_id) for family, (dataset_id, *_) in FAMILIES.items()}, root


@pytest.fixture
def minari_families(minari_families_made, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(minari_families_made[1] / "datasets"))
    return minari_families_made


@pytest.mark.parametrize("family", list(FAMILIES))
def test_minari_family_round_trip(minari_families, family):
    from torchrl_pql.data.minari import observation_order
    from torchrl_pql.evaluate import make_torchrl_env

    datasets, root = minari_families
    dataset_id, env_id, obs_dim, keys = FAMILIES[family]
    data = load_minari(dataset_id, root=root / "torchrl", download=False)
    td, episodes = data.data, sorted(datasets[family].iterate_episodes(), key=lambda e: e.id)
    assert data.observation_dim == obs_dim and data.observation_keys == keys

    def leaf(observations, path):
        return np.asarray(observations if not path else leaf(observations[path[0]], path[1:]))

    def flat(observations):
        return np.concatenate([leaf(observations, k) for k in observation_order(observations)], -1)

    obs = np.concatenate([flat(e.observations)[:-1] for e in episodes]).astype(np.float32)
    next_obs = np.concatenate([flat(e.observations)[1:] for e in episodes]).astype(np.float32)
    assert np.abs(obs).sum() > 0  # not torchrl 0.15's zeros
    np.testing.assert_array_equal(td["observation"].numpy(), obs)
    np.testing.assert_array_equal(td["next", "observation"].numpy(), next_obs)
    space = datasets[family].spec.action_space
    actions = np.concatenate([e.actions for e in episodes])
    np.testing.assert_allclose(td["action"].numpy(), np.clip(2 * (actions - space.low) / (space.high - space.low) - 1, -1 + 1e-5, 1 - 1e-5), atol=1e-6)
    np.testing.assert_allclose(td["next", "reward"].squeeze(-1).numpy(), np.concatenate([e.rewards for e in episodes]).astype(np.float32))
    np.testing.assert_array_equal(td["next", "terminated"].squeeze(-1).numpy(), np.concatenate([e.terminations for e in episodes]))
    ends = np.cumsum([len(e.actions) for e in episodes]) - 1
    np.testing.assert_array_equal(np.nonzero(td["next", "done"].squeeze(-1).numpy())[0], ends)
    np.testing.assert_array_equal(td["episode"].numpy(), np.repeat([e.id for e in episodes], [len(e.actions) for e in episodes]))
    # The evaluation environment is recovered (gymnasium-robotics for Adroit and AntMaze)
    # and its observation is flattened in the dataset's order.
    env, max_steps = make_torchrl_env(data, seed=0)
    assert max_steps == 25 and env.observation_spec["observation"].shape == (obs_dim,)
    if keys is not None:
        from tensordict import TensorDict

        raw, _ = data.make_env().reset(seed=3)
        tensors = TensorDict({k: torch.as_tensor(leaf(raw, k), dtype=torch.float32) for k in keys})
        concatenated = env.transform[-1](tensors)
        np.testing.assert_array_equal(concatenated["observation"].numpy(), flat(raw).astype(np.float32))
        assert f"a dict, flattened in the order {', '.join('/'.join(k) for k in keys)}" in data.summary()


def rollout_by_hand(actor, make_env, keys, *, seed):
    """One episode as ``torchrl-pql eval --seed`` plays it, written with gymnasium alone: the
    environment reset with ``seed`` (torchrl's set_seed), then twice more, and one noise draw
    spent (torchrl 0.15's Evaluator resets its collector's env twice and calls the policy once
    before the first episode); per step the observation (a dict flattened in ``keys``' order) in
    float32, fresh noise from a generator seeded ``seed``, the action clip(mu(s, z)) mapped from
    [-1, 1] to the action space's bounds. Returns the float32 rewards' sum and the episode length."""
    env = make_env()
    low, high = env.action_space.low.astype(np.float64), env.action_space.high.astype(np.float64)
    env.reset(seed=seed)
    env.reset()
    observation, _ = env.reset()
    generator, total, steps = torch.Generator().manual_seed(seed), 0.0, 0
    torch.randn(actor.action_dim, generator=generator)

    def leaf(obs, path):
        return np.asarray(obs if not path else leaf(obs[path[0]], path[1:]), np.float64).reshape(-1)

    while True:
        flat = np.concatenate([leaf(observation, k) for k in keys]) if keys else np.asarray(observation)
        with torch.no_grad():
            noise = torch.randn(actor.action_dim, generator=generator)
            unit = actor(torch.as_tensor(flat, dtype=torch.float32), noise).numpy().astype(np.float64)
        observation, reward, terminated, truncated, _ = env.step((low + (unit + 1) * (high - low) / 2).astype(np.float32))
        total, steps = total + float(np.float32(reward)), steps + 1
        if terminated or truncated:
            env.close()
            return total, steps


@pytest.mark.slow
@pytest.mark.parametrize("family", list(FAMILIES))
def test_minari_family_trains_and_evaluates_through_the_cli(minari_families, family, tmp_path, capsys):
    # eval's return and episode length are those of the trained policy's episode, played by hand
    # on the recovered environment (rollout_by_hand), not merely a finite number.
    import json

    import torchrl_pql
    from torchrl_pql._compat import import_gymnasium_robotics
    from torchrl_pql.cli import main

    datasets, root = minari_families
    dataset_id, _, _, keys = FAMILIES[family]
    run = tmp_path / "run"
    args = ["train", f"minari:{dataset_id}", "--data-dir", str(root / "cli"), "--run-dir", str(run), "--hidden-sizes", "16", "16",
            "--batch-size", "32", "--log-interval", "2", "--no-progress", "--steps", "2", "--eval-interval", "2", "--eval-episodes", "1"]
    assert main(args) == 0
    assert "eval return" in capsys.readouterr().out
    assert main(["eval", str(run), "--episodes", "1", "--seed", "7", "--data-dir", str(root / "cli")]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["step"] == 2 and 1 <= result["episode_length"] <= 25 and np.isfinite(result["return"])
    actor = torchrl_pql.load_policy(run, data_dir=root / "cli").module  # the checkpoint's one-step actor
    import_gymnasium_robotics()  # registers Adroit, AntMaze and Kitchen (with the joint-type shim)
    total, steps = rollout_by_hand(actor, datasets[family].recover_environment, keys, seed=7)
    assert result["episode_length"] == steps and result["return"] == pytest.approx(total, rel=1e-5, abs=1e-4)


@pytest.mark.slow
def test_antmaze_by_name_trains_and_evaluates_through_the_cli(antmaze_files, tmp_path, capsys, no_network):
    """`torchrl-pql train ogbench:antmaze-large-navigate-singletask-v0` on a file under the
    official name: FQL's antmaze preset, a few steps, one episode on the real environment."""
    import json
    import shutil

    from torchrl_pql.cli import main

    root, _ = antmaze_files
    shutil.copytree(root, tmp_path / "ogbench")
    run = tmp_path / "run"
    args = ["train", "ogbench:antmaze-large-navigate-singletask-v0", "--data-dir", str(tmp_path), "--run-dir", str(run),
            "--hidden-sizes", "16", "16", "--batch-size", "32", "--log-interval", "2", "--no-progress", "--steps", "2",
            "--eval-interval", "2", "--eval-episodes", "1"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "dataset      ogbench:antmaze-large-navigate-singletask-task1-v0" in out and "eval success" in out
    config = json.loads((run / "config.json").read_text())
    assert config["loss"]["alpha"] == 10.0 and config["loss"]["q_aggregation"] == "min" and config["loss"]["gamma"] == 0.99
    assert main(["eval", str(run), "--episodes", "1", "--data-dir", str(tmp_path)]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["episode_length"] == 1000 and result["success"] in (0.0, 100.0)
    assert main(["info", "ogbench:antmaze-large-navigate-v0", "--data-dir", str(tmp_path)]) == 0
    assert "validation   29 transitions" in capsys.readouterr().out


# ----------------------------------------------------------------------------- D4RL gym-mujoco

D4RL_URL = "http://rail.eecs.berkeley.edu/datasets/offline_rl/gym_mujoco_v2/hopper_medium_replay-v2.hdf5"


@pytest.fixture(scope="module")
def d4rl_file(tmp_path_factory):
    """The committed random-action Hopper-v4 episodes in D4RL's v2 layout under the name of
    D4RL's file, copied here: one ends by termination, two by a timeout, and the last is cut
    off without a flag."""
    root = copy_fixtures(tmp_path_factory, "d4rl/hopper_medium_replay-v2.hdf5") / "d4rl"
    arrays = read_hdf5(root / "hopper_medium_replay-v2.hdf5")
    ends = np.nonzero(arrays["terminals"] | arrays["timeouts"])[0]
    assert arrays["terminals"][ends].tolist() == [True, False, False] and not arrays["timeouts"][-1]  # the layout above
    return root, arrays


def serve_d4rl(monkeypatch, root):
    """D4RL's server, as torchrl's downloader (``urllib.request.urlretrieve``) sees it: the
    file of ``root`` named like the URL's; returns the URLs asked for."""
    import shutil
    import urllib.request

    asked = []

    def urlretrieve(url, filename, *args, **kwargs):
        asked.append(url)
        shutil.copyfile(root / url.rsplit("/", 1)[1], filename)
        return filename, None

    monkeypatch.setattr(urllib.request, "urlretrieve", urlretrieve)
    return asked


def test_d4rl_by_name_reads_like_qlearning_dataset(d4rl_file, tmp_path, monkeypatch):
    """torchrl's D4RL download, given our file as the server's answer, then the transitions of
    d4rl.qlearning_dataset (terminate_on_end=False), field by field."""
    from torchrl_pql.evaluate import scores

    root, file = d4rl_file
    asked = serve_d4rl(monkeypatch, root)
    data = load_dataset("d4rl:hopper-medium-replay-v2", data_dir=tmp_path)
    assert asked == [D4RL_URL]
    # qlearning_dataset: every row but the last and the timeouts; next observation from the following row
    rows = np.array([i for i in range(len(file["rewards"]) - 1) if not file["timeouts"][i]])
    assert len(rows) == len(file["rewards"]) - 1 - 2
    td = data.data
    terminal = file["terminals"][rows]
    np.testing.assert_array_equal(td["observation"].numpy(), file["observations"][rows])
    np.testing.assert_array_equal(td["action"].numpy(), np.clip(file["actions"][rows], -1 + 1e-5, 1 - 1e-5))
    np.testing.assert_array_equal(td["next", "observation"].numpy()[~terminal], file["observations"][rows + 1][~terminal])
    assert not td["next", "observation"][terminal].any()  # zeroed by torchrl; the mask is 0 there
    np.testing.assert_array_equal(td["next", "reward"].numpy(), file["rewards"][rows][:, None])
    np.testing.assert_array_equal(td["next", "terminated"].numpy(), terminal[:, None])
    assert torch.equal(td["next", "done"], td["next", "terminated"])
    episode = np.concatenate([[0], np.cumsum(file["terminals"] | file["timeouts"])[:-1]])
    np.testing.assert_array_equal(td["episode"].numpy(), episode[rows])
    assert data.hub == "d4rl" and data.ref_scores == (-20.272305, 3234.3)
    assert scores({"eval/reward": 3234.3, "eval/episode_length": 1000.0}, data)["normalized_score"] == pytest.approx(100.0)
    assert "transitions  56" in data.summary() and "episodes     4" in data.summary()
    env = data.make_env()
    assert env.spec.id == "Hopper-v4" and env.spec.max_episode_steps == 1000
    env.close()
    again = load_dataset("d4rl:hopper-medium-replay-v2", data_dir=tmp_path)  # torchrl's copy: no second download
    assert asked == [D4RL_URL] and torch.equal(again.data["observation"], td["observation"])


def _bad_d4rl(path, key, change):
    import h5py

    with h5py.File(path, "a") as file:
        value = file[key][:]
        del file[key]
        if change is not None:
            file[key] = change(value)


@pytest.mark.parametrize(
    "key,change,match",
    [
        ("terminals", None, r"missing key\(s\) \['terminals'\]"),
        ("observations", lambda v: np.where(np.arange(len(v))[:, None] == 7, np.nan, v), r"key 'observations' has 11 non-finite values .* rows \[7\]"),
        ("actions", lambda v: v[:-3], "mismatched lengths"),
        ("observations", lambda v: v[:, :10], r"key 'observations' has shape \(59, 10\), expected \(59, 11\)"),
        ("rewards", lambda v: v[:, None], r"key 'rewards' has shape \(59, 1\), expected \(59,\)"),
        ("actions", lambda v: v * 2, "key 'actions' has .* values outside the action space"),
    ],
)
def test_bad_d4rl_files_are_named(d4rl_file, tmp_path, monkeypatch, key, change, match):
    import shutil

    root, _ = d4rl_file
    served = tmp_path / "server"
    served.mkdir()
    shutil.copyfile(root / "hopper_medium_replay-v2.hdf5", served / "hopper_medium_replay-v2.hdf5")
    _bad_d4rl(served / "hopper_medium_replay-v2.hdf5", key, change)
    serve_d4rl(monkeypatch, served)
    with pytest.raises(DatasetError, match=match) as info:
        load_dataset("d4rl:hopper-medium-replay-v2", data_dir=tmp_path)
    message = str(info.value)
    assert "\n" not in message and message.startswith("d4rl:hopper-medium-replay-v2: hopper_medium_replay-v2.hdf5: ")
    if "outside the action space" in match:  # checked after torchrl stored the file
        assert message.endswith(f"torchrl's copy of the file is {tmp_path / 'd4rl' / 'hopper-medium-replay-v2'}")


def test_d4rl_download_offline_is_one_line(tmp_path, no_network):
    with pytest.raises(DatasetError) as info:
        load_dataset("d4rl:hopper-medium-replay-v2", data_dir=tmp_path)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"d4rl:hopper-medium-replay-v2: the download of {D4RL_URL} failed (URLError: ")
    assert message.endswith(f"it would be saved as {tmp_path / 'd4rl' / 'hopper-medium-replay-v2'}")
    assert not (tmp_path / "d4rl" / "hopper-medium-replay-v2").exists()
    with pytest.raises(DatasetError, match="hopper-medium-replay-v2 is missing and downloading is off"):
        load_dataset("d4rl:hopper-medium-replay-v2", data_dir=tmp_path, download=False)


@pytest.mark.parametrize("name", ["hopper-medium-v0", "ant-medium-v2", "hopper-full-replay-v2", "hopper-medium", "maze2d-umaze-v1"])
def test_bad_d4rl_names_are_one_line(name):
    with pytest.raises(DatasetError) as info:
        load_dataset(f"d4rl:{name}")
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"'d4rl:{name}' is not a D4RL gym-mujoco v2 dataset")
    assert "env halfcheetah, hopper, walker2d and level random, medium, medium-replay, medium-expert, expert" in message


def test_d4rl_names_are_torchrl_s_and_environments_gymnasium_s(tmp_path, monkeypatch):
    """Every accepted name has its file in torchrl's D4RL table, and its Gymnasium v4
    environment has D4RL's observation and action sizes, actions in [-1, 1]."""
    monkeypatch.chdir(tmp_path)  # MuJoCo writes MUJOCO_LOG.TXT (half_cheetah.xml's deprecated settotalmass) here
    from torchrl.data.datasets.d4rl_infos import D4RL_DATASETS

    from torchrl_pql.data.d4rl import D4RL_ENVS, D4RL_LEVELS, make_d4rl_env

    base = "http://rail.eecs.berkeley.edu/datasets/offline_rl/gym_mujoco_v2"
    for env_name in D4RL_ENVS:
        for level in D4RL_LEVELS:
            assert D4RL_DATASETS[f"{env_name}-{level}-v2"] == f"{base}/{env_name}_{level.replace('-', '_')}-v2.hdf5"
    for env_name, (obs, act) in {"halfcheetah": (17, 6), "hopper": (11, 3), "walker2d": (17, 6)}.items():
        env = make_d4rl_env(env_name)
        assert env.observation_space.shape == (obs,) and env.action_space.shape == (act,)
        assert (env.action_space.low == -1).all() and (env.action_space.high == 1).all()
        env.close()


@pytest.mark.slow
def test_d4rl_by_name_trains_and_evaluates_through_the_cli(d4rl_file, tmp_path, monkeypatch, capsys, no_network):
    """`torchrl-pql train d4rl:hopper-medium-replay-v2` downloads through torchrl (our file as
    the server's answer), trains with the gym-mujoco preset and evaluates on Hopper-v4."""
    import json

    from torchrl_pql.cli import main

    root, _ = d4rl_file
    asked = serve_d4rl(monkeypatch, root)
    run = tmp_path / "run"
    args = ["train", "d4rl:hopper-medium-replay-v2", "--data-dir", str(tmp_path), "--run-dir", str(run),
            "--hidden-sizes", "16", "16", "--batch-size", "32", "--log-interval", "2", "--no-progress", "--steps", "2",
            "--eval-interval", "2", "--eval-episodes", "1", "--threads", "1"]
    assert main(args) == 0
    assert "dataset      d4rl:hopper-medium-replay-v2" in capsys.readouterr().out
    assert json.loads((run / "config.json").read_text())["loss"]["normalize_q_loss"] is True
    assert main(["eval", str(run), "--episodes", "1", "--data-dir", str(tmp_path)]) == 0
    result = json.loads(capsys.readouterr().out)
    low, high = -20.272305, 3234.3
    assert 1 <= result["episode_length"] <= 1000 and np.isfinite(result["normalized_score"])
    assert result["normalized_score"] == pytest.approx(100 * (result["return"] - low) / (high - low))
    assert asked == [D4RL_URL]  # eval read torchrl's copy


def test_d4rl_unflagged_episode_end_keeps_the_file_s_next_observation(d4rl_file, tmp_path, monkeypatch):
    """A row whose next_observations is not the following row's observation, with neither
    flag, ends an episode unflagged: it keeps the file's next observation, starts a new
    episode id after it, and the summary counts it."""
    import shutil

    root, file = d4rl_file
    served = tmp_path / "server"
    served.mkdir()
    shutil.copyfile(root / "hopper_medium_replay-v2.hdf5", served / "hopper_medium_replay-v2.hdf5")
    assert not file["terminals"][3] and not file["timeouts"][3]
    moved = file["next_observations"][3] + 1
    _bad_d4rl(served / "hopper_medium_replay-v2.hdf5", "next_observations", lambda v: np.where(np.arange(len(v))[:, None] == 3, moved, v))
    serve_d4rl(monkeypatch, served)
    data = load_dataset("d4rl:hopper-medium-replay-v2", data_dir=tmp_path / "changed")
    td = data.data
    np.testing.assert_array_equal(td["next", "observation"][3].numpy(), moved.astype(np.float32))
    episode = td["episode"].numpy()
    assert episode[3] == 0 and episode[4] == 1 and np.all(np.diff(episode) >= 0)
    assert not td["next", "terminated"][3]
    assert "note         1 rows end an episode with no terminal or timeout flag" in data.summary()
    serve_d4rl(monkeypatch, root)  # the unchanged file has no such row
    assert "note" not in load_dataset("d4rl:hopper-medium-replay-v2", data_dir=tmp_path / "unchanged").summary()


def test_unflagged_ends_ignore_float_noise_as_fql_does():
    """FQL's get_dataset joins rows whose observations are within 1e-6 (Euclidean norm)."""
    obs = np.zeros((4, 3), dtype=np.float32)
    following = obs.copy()
    following[1, 0] = 1e-7  # float noise: the same episode
    following[2, 2] = 1e-3  # a different observation: an unflagged end
    following[3, 1] = 1.0  # flagged: not counted
    ends = np.array([False, False, False, True])
    np.testing.assert_array_equal(unflagged_ends(obs, following, ends), [False, False, True, False])


def test_truncated_d4rl_file_is_one_line(d4rl_file, tmp_path, monkeypatch):
    root, _ = d4rl_file
    served = tmp_path / "server"
    served.mkdir()
    (served / "hopper_medium_replay-v2.hdf5").write_bytes((root / "hopper_medium_replay-v2.hdf5").read_bytes()[:5000])
    serve_d4rl(monkeypatch, served)
    with pytest.raises(DatasetError, match=rf"the download of {D4RL_URL} failed \(OSError: .*truncated file") as info:
        load_dataset("d4rl:hopper-medium-replay-v2", data_dir=tmp_path)
    assert "\n" not in str(info.value) and not (tmp_path / "d4rl" / "hopper-medium-replay-v2").exists()


def test_bad_data_through_the_cli_is_one_line_with_status_2(ogbench_file, tmp_path, capsys):
    from torchrl_pql.cli import main

    with np.load(ogbench_file) as file:
        arrays = dict(file)
    arrays["observations"][7, 3] = np.nan
    bad = tmp_path / "cube-single-play-bad-v0.npz"
    np.savez(bad, **arrays)
    assert main(["info", str(bad)]) == 2
    assert main(["train", str(bad), "--steps", "1", "--run-dir", str(tmp_path / "run"), "--data-dir", str(tmp_path)]) == 2
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("torchrl-pql:")]
    assert len(errors) == 2 and all(f"{bad}: key 'observations' has 1 non-finite values (NaN or inf) in rows [7]" in e for e in errors), errors
    assert not (tmp_path / "run").exists()  # nothing written


def test_info_prints_the_summary_of_an_npz_a_minari_and_a_d4rl_dataset(ogbench_file, minari_families, d4rl_file, tmp_path,
                                                                        monkeypatch, capsys):
    """``torchrl-pql info`` on each kind of spec that loads: the numbers of the data it read."""
    from torchrl_pql.cli import main

    assert main(["info", str(ogbench_file)]) == 0
    out = capsys.readouterr().out
    assert "transitions  100\nepisodes     2\nobservation  28\naction       5 (" in out  # 2 play episodes of 50 steps
    assert out.splitlines()[0] == "dataset      ogbench:cube-single-play-singletask-task2-v0" and "validation   " in out
    datasets, root = minari_families
    family = next(iter(FAMILIES))
    dataset_id, _, obs_dim, _ = FAMILIES[family]
    assert main(["info", f"minari:{dataset_id}", "--data-dir", str(tmp_path / "cache")]) == 0
    out = capsys.readouterr().out
    steps = sum(len(e.actions) for e in datasets[family].iterate_episodes())
    assert f"dataset      minari:{dataset_id}\n" in out and f"transitions  {steps:,}\nepisodes     3\nobservation  {obs_dim}\n" in out
    serve_d4rl(monkeypatch, d4rl_file[0])
    assert main(["info", "d4rl:hopper-medium-replay-v2", "--data-dir", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    rows = len(d4rl_file[1]["rewards"]) - 1 - 2  # qlearning_dataset's: the last row and the two timeouts go
    assert "dataset      d4rl:hopper-medium-replay-v2\n" in out and f"transitions  {rows:,}\n" in out
    assert f"terminated   {int(d4rl_file[1]['terminals'].sum()):,} transitions" in out
