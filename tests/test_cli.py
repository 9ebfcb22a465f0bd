"""End to end through the console script: generate -> train -> eval -> resume, on tiny data."""
import json
import pathlib
import signal
import subprocess
import sys
import time

import pytest
from helpers import create_minari_dataset

from torchrl_pql.cli import main

pytestmark = pytest.mark.slow  # every test here runs the console script end to end

TINY = ["--hidden-sizes", "16", "16", "--batch-size", "32", "--log-interval", "2", "--no-progress"]


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli-data")
    assert main(["generate", "cube-single", "--episodes", "2", "--workers", "1", "--data-dir", str(path), "--no-progress"]) == 0
    return path


@pytest.fixture(scope="module")
def tiny_run(data_dir, tmp_path_factory):
    """A 4-step run on the 2-episode data, no evaluation: for the commands that read a trained run."""
    run = tmp_path_factory.mktemp("tiny") / "run"
    assert main(["train", str(data_dir / "ogbench" / "cube-single-play-2ep-v0.npz"), "--data-dir", str(data_dir),
                 "--run-dir", str(run), *TINY, "--steps", "4", "--eval-episodes", "0"]) == 0
    return run


def test_ogbench_generate_train_eval_resume(data_dir, tmp_path, capsys):
    npz = data_dir / "ogbench" / "cube-single-play-2ep-v0.npz"
    assert npz.exists() and npz.with_name("cube-single-play-2ep-v0-val.npz").exists()
    run = tmp_path / "run"
    args = ["train", str(npz), "--data-dir", str(data_dir), "--run-dir", str(run), *TINY,
            "--eval-interval", "4", "--eval-episodes", "1", "--checkpoint-interval", "4"]
    assert main([*args, "--steps", "4"]) == 0
    out = capsys.readouterr().out
    assert "transitions  2,000" in out and "eval success" in out and "curves.png" in out
    config = json.loads((run / "config.json").read_text())
    assert config["loss"]["alpha"] == 300.0  # FQL's cube preset
    assert config["loss"]["jacobian_regularizer"]["weight"] == 0.015 and config["loss"]["time_sampler"]["alpha"] == 3.0
    assert main([*args, "--steps", "8", "--resume"]) == 0
    assert "resumed" in capsys.readouterr().out
    metrics = json.loads((run / "metrics.json").read_text())
    assert [r["step"] for r in metrics["eval"]] == [4, 8]
    assert metrics["train"][-1]["step"] == 8
    assert (run / "curves.png").stat().st_size > 1000
    assert main(["eval", str(run), "--episodes", "1", "--data-dir", str(data_dir)]) == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out)
    assert result["step"] == 8 and 0 <= result["success"] <= 100
    assert "eval: 100%" in captured.err and "1/1" in captured.err  # the progress bar, in episodes


def test_ogbench_evaluation_env_has_the_specs_it_writes(data_dir, capsys):
    """``success`` is declared with the (1,) shape the env writes: torchrl inferred (), and the
    collector's preallocated rollout was resized on every evaluation (deprecated in torch)."""
    import warnings

    from torchrl.envs.utils import check_env_specs

    from torchrl_pql import make_pql_networks
    from torchrl_pql.data import load_dataset
    from torchrl_pql.evaluate import evaluate, make_torchrl_env

    data = load_dataset(str(data_dir / "ogbench" / "cube-single-play-2ep-v0.npz"), data_dir=data_dir)
    env, _ = make_torchrl_env(data, seed=0)
    assert env.full_observation_spec["success"].shape == (1,)
    _, actor, _ = make_pql_networks(data.observation_dim, data.action_dim, hidden_sizes=[16])
    with warnings.catch_warnings():
        warnings.filterwarnings("error", "An output with one or more elements was resized")
        check_env_specs(env)
        assert env.rollout(5)["next", "success"].shape == (5, 1)
        result = evaluate(actor, data, episodes=2, progress=True)  # through torchrl's Evaluator and its collector
    assert result["episode_length"] == 200 and result["success"] in (0.0, 50.0, 100.0)
    bar = capsys.readouterr().err.replace("\r", "\n").splitlines()
    counts = [line.split("|")[2].split()[0] for line in bar if line.startswith("eval:")]
    assert counts[0] == "0/2" and counts[-1] == "2/2" and set(counts) <= {"0/2", "1/2", "2/2"}


@pytest.mark.slow
def test_online_fine_tuning_after_the_offline_steps(data_dir, tmp_path, capsys):
    npz = data_dir / "ogbench" / "cube-single-play-2ep-v0.npz"
    run = tmp_path / "online"
    argv = ["train", str(npz), "--data-dir", str(data_dir), "--run-dir", str(run), *TINY, "--threads", "1",
            "--steps", "4", "--online-steps", "20", "--eval-interval", "1000", "--eval-episodes", "1"]
    assert main(argv) == 0
    metrics = json.loads((run / "metrics.json").read_text())
    assert [r["step"] for r in metrics["eval"]] == [4, 24]  # the end of the offline phase and of the run
    assert metrics["train"][-1]["step"] == 24 and metrics["train"][-1]["online_frames"] == 20
    assert metrics["config"]["trainer"]["online_steps"] == 20 and metrics["config"]["data"]["balanced_sampling"] is False
    assert main([*argv, "--balanced-sampling", "--anneal-steps", "10", "--run-dir", str(tmp_path / "balanced")]) == 0
    assert main([*argv, "--anneal-steps", "10", "--run-dir", str(tmp_path / "bad")]) == 2
    assert "data.anneal_steps" in capsys.readouterr().err


def test_embedded_default(data_dir, tmp_path, capsys, monkeypatch):
    # `torchrl-pql train` with no dataset: generates (here: reuses the cached file) the
    # quick-start dataset and trains with QUICKSTART's settings, which explicit flags override.
    import torchrl_pql.cli as cli

    monkeypatch.setattr(cli, "EMBEDDED_EPISODES", 2)
    monkeypatch.chdir(data_dir.parent)  # a relative --data-dir: the run still names its data by an absolute path
    run = tmp_path / "default"
    argv = ["train", "--data-dir", data_dir.name, "--run-dir", str(run), "--steps", "2", *TINY, "--eval-episodes", "0"]
    assert main(argv) == 0
    config = json.loads((run / "config.json").read_text())
    assert config["data"]["dataset"] == str(data_dir / "ogbench" / "cube-single-play-2ep-v0.npz")
    assert config["eval"]["interval"] == cli.EMBEDDED_DEFAULT["eval.interval"] and config["trainer"]["steps"] == 2
    assert config["networks"]["hidden_sizes"] == [16, 16] and config["loss"]["alpha"] == 300.0
    assert config["trainer"]["compile"] is True  # the default trains a torch.compile'd loss
    assert "metrics" in capsys.readouterr().out
    for empty in ("data.dataset=", "data.dataset=null"):  # an empty dataset override is no dataset: the default
        other = tmp_path / empty.replace("=", "-")
        assert main([*argv[:3], "--run-dir", str(other), "--steps", "1", *TINY, "--eval-episodes", "0", "--no-compile", empty]) == 0
        assert json.loads((other / "config.json").read_text())["data"]["dataset"] == config["data"]["dataset"]


def test_minari_train_and_eval(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    create_minari_dataset(
        tmp_path / "minari", "pqlcli/pendulum/random-v0", episodes=4, steps=30, ref_min_score=-300.0, ref_max_score=-100.0
    )
    run = tmp_path / "run"
    args = ["train", "minari:pqlcli/pendulum/random-v0", "--data-dir", str(tmp_path / "cache"), "--run-dir", str(run),
            *TINY, "--steps", "4", "--eval-interval", "4", "--eval-episodes", "1", "--variant", "divergence"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "minari:pqlcli/pendulum/random-v0" in out and "eval return" in out
    assert main(["eval", str(run), "--episodes", "1", "--data-dir", str(tmp_path / "cache")]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["episode_length"] == 30
    # D4RL-style normalised score from the dataset's reference returns.
    assert result["normalized_score"] == pytest.approx(100 * (result["return"] + 300) / 200)


@pytest.mark.parametrize(
    "argv,message",
    [
        (["train", "ogbench:cube-single-play-singletask-v0"], "cube-single-play-v0.npz is missing and its download"),
        (["train", "nonsense"], "unknown dataset 'nonsense'"),
        (["eval", "/nonexistent/run"], "not a run directory"),
        (["info", "minari:nobody/none-v0"], "minari:nobody/none-v0"),
        (["info", "d4rl:hopper-medium-v2"], "the download of http://rail.eecs.berkeley.edu/datasets/offline_rl/gym_mujoco_v2/hopper_medium-v2.hdf5 failed"),
        (["info", "d4rl:ant-medium-v2"], "is not a D4RL gym-mujoco v2 dataset"),
    ],
)
def test_bad_input_gives_one_line_errors(argv, message, tmp_path, capsys, no_network):
    assert main([*argv, "--data-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("torchrl-pql: error:") and message in err and "\n" not in err


def test_run_dir_that_is_a_file(data_dir, tmp_path, capsys):
    npz = data_dir / "ogbench" / "cube-single-play-2ep-v0.npz"
    not_dir = tmp_path / "taken"
    not_dir.write_text("x")
    assert main(["train", str(npz), "--run-dir", str(not_dir), "--data-dir", str(data_dir), *TINY, "--steps", "1"]) == 2
    # Library warnings (gymnasium's) may precede it on stderr; the error itself is one line.
    stderr = capsys.readouterr().err
    err = [line for line in stderr.splitlines() if line.startswith("torchrl-pql:")]
    assert "Traceback" not in stderr and len(err) == 1 and err[0].startswith("torchrl-pql: error:") and "taken" in err[0]


def test_unknown_flag_and_unreadable_data_dir(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_status:
        main(["train", "--bogus"])
    err = capsys.readouterr().err
    assert exit_status.value.code == 2 and "unrecognized arguments: --bogus" in err
    assert "Traceback" not in err
    not_dir = tmp_path / "file"
    not_dir.write_text("x")
    assert main(["info", "ogbench:cube-single-play-singletask-v0", "--data-dir", str(not_dir)]) == 2
    err = capsys.readouterr().err
    assert "is not a directory" in err and "Traceback" not in err


def test_dotted_overrides_and_async_evaluation(data_dir, tmp_path, capsys):
    # Hydra-style key=value overrides beside the flags; evaluation in the Evaluator's thread.
    npz = data_dir / "ogbench" / "cube-single-play-2ep-v0.npz"
    run = tmp_path / "run"
    argv = ["train", str(npz), "loss.jacobian_regularizer.weight=0.02", "loss.time_sampler.beta=2.0", "--discount", "0.9",
            "--data-dir", str(data_dir), "--run-dir", str(run), *TINY, "--steps", "4", "--eval-interval", "2",
            "--eval-episodes", "1", "--eval-mode", "async", "--checkpoint-interval", "2"]
    assert main(argv) == 0
    config = json.loads((run / "config.json").read_text())
    assert config["loss"]["jacobian_regularizer"]["weight"] == 0.02 and config["loss"]["time_sampler"]["beta"] == 2.0
    assert config["loss"]["gamma"] == 0.9 and config["eval"]["mode"] == "async"
    metrics = json.loads((run / "metrics.json").read_text())
    assert {r["step"] for r in metrics["eval"]} <= {2, 4} and metrics["eval"], metrics["eval"]
    assert main(["train", str(npz), "loss.jacobian_regularizer.wieght=1", "--data-dir", str(data_dir)]) == 2
    assert "loss.jacobian_regularizer.wieght" in capsys.readouterr().err


def test_evaluation_does_not_perturb_training(data_dir, tmp_path):
    npz = data_dir / "ogbench" / "cube-single-play-2ep-v0.npz"
    histories = {}
    for episodes in ("0", "1"):
        run = tmp_path / f"eval{episodes}"
        assert main(["train", str(npz), "--data-dir", str(data_dir), "--run-dir", str(run), *TINY, "--steps", "6",
                     "--eval-interval", "2", "--eval-episodes", episodes, "--log-interval", "1"]) == 0
        histories[episodes] = json.loads((run / "metrics.json").read_text())
    assert len(histories["1"]["eval"]) == 3 and not histories["0"]["eval"]
    keys = ("loss_flow", "loss_pde", "loss_actor", "loss_qvalue", "grad_norm")
    assert [[r[k] for k in keys] for r in histories["0"]["train"]] == [[r[k] for k in keys] for r in histories["1"]["train"]]



@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_checkpoints_and_exits_130(data_dir, tmp_path, sig):
    from test_trainer import wait_for

    npz = data_dir / "ogbench" / "cube-single-play-2ep-v0.npz"
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "torchrl_pql.cli", "train", str(npz), "--data-dir", str(data_dir), "--run-dir", str(run),
         *TINY, "--steps", "10000000", "--log-interval", "1", "--eval-episodes", "0", "--checkpoint-interval", "1000000"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        wait_for(run / "logs" / "scalars" / "train" / "loss_flow.csv")
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=120)
    finally:  # a 10^7-step run is not left behind
        proc.kill()
        proc.wait(timeout=60)
    assert proc.returncode == 130, err[-2000:]
    assert f"torchrl-pql: interrupted: {signal.Signals(sig).name} at step" in err
    checkpoints = sorted((run / "checkpoints").iterdir())
    assert len(checkpoints) == 1 and int(checkpoints[0].name.split("-")[1]) > 0


def test_diagnose_a_trained_run(tiny_run, data_dir, tmp_path, capsys):
    capsys.readouterr()
    assert main(["diagnose", str(tiny_run), "--batch", "64", "--out", str(tmp_path / "flow"), "--data-dir", str(data_dir)]) == 0
    out = capsys.readouterr().out
    assert "| run | pql | 0.015 | 4 |" in out
    assert "- noise sensitivity: E||d action / d noise||²_F" in out  # the columns explained below the table
    assert "- straightness:" in (tmp_path / "flow.md").read_text()
    result = json.loads((tmp_path / "flow.json").read_text())[0]
    assert len(result["jacobian_norm_sq"]) == 20 and result["batch"] == 64
    assert (tmp_path / "flow.png").stat().st_size > 1000


def _snapshot(run):
    """config.json and every checkpoint file, byte for byte."""
    return {p.relative_to(run).as_posix(): p.read_bytes() for p in sorted(run.rglob("*"))
            if p.is_file() and (p.name == "config.json" or "checkpoints" in p.parts)}


def test_a_resume_with_other_settings_is_refused_and_leaves_the_run_as_it_was(data_dir, tmp_path, capsys):
    npz = data_dir / "ogbench" / "cube-single-play-2ep-v0.npz"
    run = tmp_path / "run"
    args = ["train", str(npz), "--data-dir", str(data_dir), "--run-dir", str(run), *TINY, "--eval-episodes", "0",
            "--checkpoint-interval", "2"]
    assert main([*args, "--steps", "4"]) == 0
    before = _snapshot(run)
    for change, key, old, new in [(["--hidden-sizes", "8", "8"], "networks.hidden_sizes", "[16, 16]", "[8, 8]"),
                                  (["loss.jacobian_regularizer.weight=0.02"], "loss.jacobian_regularizer.weight", "0.015", "0.02")]:
        capsys.readouterr()
        assert main([*args, "--steps", "8", "--resume", *change]) == 2
        errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("torchrl-pql:")]
        assert len(errors) == 1 and f"{key}: {old} there, {new} here" in errors[0], errors
        assert _snapshot(run) == before
    assert main([*args, "--steps", "6", "--resume"]) == 0  # a free setting (the budget) may change
    assert "resume: trainer.steps: 4 -> 6" in capsys.readouterr().out


def test_a_second_train_in_a_busy_run_directory_exits_2_naming_the_other_process(data_dir, tmp_path, capsys):
    npz = data_dir / "ogbench" / "cube-single-play-2ep-v0.npz"
    run = tmp_path / "run"
    command = [sys.executable, "-m", "torchrl_pql.cli", "train", str(npz), "--data-dir", str(data_dir), "--run-dir", str(run),
               *TINY, "--eval-episodes", "0", "--checkpoint-interval", "1000000", "--log-interval", "1"]
    first = subprocess.Popen([*command, "--steps", "10000000"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        lock, deadline = run / ".lock", time.monotonic() + 120
        while time.monotonic() < deadline and first.poll() is None:  # until the first holds the directory
            if lock.exists() and lock.read_text().startswith(f"pid {first.pid} "):
                break
            time.sleep(0.1)
        assert first.poll() is None
        assert main([*command[3:], "--steps", "4", "--resume"]) == 2
        errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("torchrl-pql:")]
        assert len(errors) == 1 and f"is in use by pid {first.pid}" in errors[0], errors
    finally:
        first.kill()  # SIGKILL: no clean-up, as in a crash
        first.wait(timeout=60)
    from torchrl_pql.rundir import hold

    with hold(run):  # the kernel released the crashed holder's lock
        pass


def _mount_tmpfs(path, size: str) -> bool:
    import uuid

    path.mkdir()
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", f"pql-{uuid.uuid4().hex[:8]}", str(path)],
                            capture_output=True, text=True)
    if result.returncode:
        print(f"no tmpfs mount here ({result.stderr.strip() or result.returncode}); test_checkpoints.py's patched "
              "free space and injected ENOSPC cover the code")
    return result.returncode == 0


def test_a_full_filesystem_ends_the_run_in_one_line_not_a_bus_error(data_dir, tmp_path, capsys):
    """The run directory on a 2 MiB filesystem (a tmpfs, where the test may mount one)."""
    from test_trainer import checkpoint_files

    from torchrl_pql.checkpoints import verify

    mount = tmp_path / "small"
    if not _mount_tmpfs(mount, "2m"):
        pytest.skip("cannot mount a tmpfs here")
    try:
        npz = data_dir / "ogbench" / "cube-single-play-2ep-v0.npz"
        run = mount / "run"
        code = main(["train", str(npz), "--data-dir", str(data_dir), "--run-dir", str(run), *TINY, "--hidden-sizes", "64", "64",
                     "--steps", "400", "--checkpoint-interval", "1", "--keep-last", "1000", "--eval-episodes", "0",
                     "--log-interval", "100"])  # in this process: no checkpoint is written through a mapping, so no SIGBUS
        errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("torchrl-pql:")]
        assert code == 2 and len(errors) == 1, errors
        assert "checkpoint" in errors[0] and str(run / "checkpoints") in errors[0], errors
        assert "no room for the step-" in errors[0] or "could not be written" in errors[0], errors
        kept = checkpoint_files(run)
        assert kept and not [p for p in (run / "checkpoints").iterdir() if p.name.startswith(".")]
        verify(kept[0])  # the last good checkpoint is whole
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def test_resume_picks_the_newest_matching_run_that_has_a_checkpoint(tmp_path):
    from torchrl_pql.config import PQLConfig
    from torchrl_pql.rundir import run_dir_for

    cfg = PQLConfig()
    older = tmp_path / "runs" / "cube-pql-seed0-20261201-100000"
    (older / "checkpoints" / "checkpoint-000000000010").mkdir(parents=True)
    (tmp_path / "runs" / "cube-pql-seed0-20261202-100000").mkdir()  # a run that failed before its first checkpoint
    assert run_dir_for(cfg, "ogbench:cube", tmp_path, resume=True) == str(older)


def test_a_bad_value_fails_before_the_data_naming_its_key_and_leaves_no_run_directory(data_dir, tmp_path, capsys):
    npz = data_dir / "ogbench" / "cube-single-play-2ep-v0.npz"
    assert main(["train", str(npz), "--data-dir", str(tmp_path), *TINY, "--beta-alpha", "-1"]) == 2
    captured = capsys.readouterr()
    assert captured.err.strip().splitlines()[-1] == "torchrl-pql: error: config: loss.time_sampler.alpha must be a finite number > 0, got -1.0"
    assert "transitions" not in captured.out and not (tmp_path / "runs").exists()


def test_a_run_trained_from_a_relative_path_evaluates_from_anywhere(data_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(data_dir)
    run = tmp_path / "run"
    assert main(["train", "ogbench/cube-single-play-2ep-v0.npz", "--data-dir", ".", "--run-dir", str(run), *TINY,
                 "--steps", "2", "--eval-episodes", "0"]) == 0
    assert json.loads((run / "config.json").read_text())["data"]["dataset"] == str(data_dir / "ogbench" / "cube-single-play-2ep-v0.npz")
    monkeypatch.chdir(tmp_path)
    capsys.readouterr()
    assert main(["eval", str(run), "--episodes", "1"]) == 0
    assert json.loads(capsys.readouterr().out)["step"] == 2


def test_load_policy_rolls_out_what_eval_evaluates(tiny_run, capsys):
    import torch

    import torchrl_pql

    run = tiny_run
    capsys.readouterr()
    assert main(["eval", str(run), "--episodes", "1", "--seed", "3", "--no-progress"]) == 0
    result = json.loads(capsys.readouterr().out)
    policy, env = torchrl_pql.load_policy(run, seed=3, return_env=True)
    before = torch.random.get_rng_state()
    with torch.no_grad():
        episode = env.rollout(1000, policy)  # a torchrl rollout, in the environment's own action bounds
    assert torch.equal(torch.random.get_rng_state(), before)  # the policy's noise has its own generator
    assert episode.shape[0] == result["episode_length"] == 200
    assert episode["next", "reward"].sum().item() == pytest.approx(result["return"], abs=1e-4)
    assert 100.0 * episode["next", "success"][-1].item() == result["success"]
    env.close()
    # the first episode eval plays (the reset after torchrl's seeded one and one more), and the second
    # noise draw of the seed's generator (the Evaluator spends one): what tells the episodes apart here
    import numpy as np

    from torchrl_pql.data import load_dataset

    cfg = json.loads((run / "config.json").read_text())
    dataset = load_dataset(cfg["data"]["dataset"], data_dir=cfg["data"]["data_dir"])
    raw = dataset.make_env()
    raw.reset(seed=3)
    raw.reset()
    first, _ = raw.reset()
    np.testing.assert_array_equal(episode["observation"][0].numpy(), first.astype(np.float32))
    generator = torch.Generator().manual_seed(3)
    torch.randn(dataset.action_dim, generator=generator)
    with torch.no_grad():
        unit = policy.module(episode["observation"][:1], torch.randn(1, dataset.action_dim, generator=generator))
    low, high = torch.as_tensor(dataset.action_low).float(), torch.as_tensor(dataset.action_high).float()
    torch.testing.assert_close(episode["action"][:1], low + (unit + 1) * (high - low) / 2)
    # (an untrained policy scores 0% and -200 whatever it does:) the rollout itself is the seed's
    for seed, same in ((3, True), (4, False)):
        again_policy, again_env = torchrl_pql.load_policy(run, seed=seed, return_env=True)
        with torch.no_grad():
            again = again_env.rollout(1000, again_policy)
        assert torch.equal(again["action"], episode["action"]) is same
        again_env.close()


def _frames(path):
    import imageio.v2 as imageio

    return imageio.mimread(path, memtest=False)


def test_eval_video_renders_each_episode_into_a_file_named_by_its_outcome(tiny_run, tmp_path, capsys, monkeypatch):
    from torchrl_pql._compat import RenderError, headless_mujoco_gl

    try:
        backend = headless_mujoco_gl()
    except RenderError as err:
        pytest.skip(f"no OpenGL backend for MuJoCo here: {err}")
    capsys.readouterr()
    assert main(["eval", str(tiny_run), "--episodes", "1", "--seed", "3", "--no-progress"]) == 0
    scored = json.loads(capsys.readouterr().out)
    assert main(["eval", str(tiny_run), "--episodes", "0", "--seed", "3", "--no-progress", "--video",
                 "--video-episodes", "2", "--video-size", "32"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert "success" not in result  # --episodes 0: videos only
    names = sorted(pathlib.Path(p).name for p in result["videos"])
    # an untrained policy fails and is charged -1 a step: 200 steps, the first episode as eval's on the same seed
    assert names == ["episode-0_success-0_return-200.0.mp4", "episode-1_success-0_return-200.0.mp4"], backend
    assert scored["success"] == 0.0 and scored["return"] == -200.0
    for path in result["videos"]:
        assert pathlib.Path(path).parent == tiny_run / "videos"
        frames = _frames(path)
        assert len(frames) == 201 and frames[0].shape == (32, 32, 3)  # the reset's frame and one per step
        assert frames[0].std() > 10 and (frames[0] != frames[-1]).any()  # a scene, and the arm moved
    # no mp4 encoder: gifs, said once
    import importlib.util

    from torchrl_pql import video

    real = importlib.util.find_spec
    monkeypatch.setattr(video.importlib.util, "find_spec", lambda name, *a: None if name == "imageio_ffmpeg" else real(name, *a))
    assert main(["eval", str(tiny_run), "--episodes", "0", "--no-progress", "--video", str(tmp_path / "gifs"),
                 "--video-episodes", "1", "--video-size", "32"]) == 0
    captured = capsys.readouterr()
    assert captured.err.count("no mp4 encoder installed") == 1
    (gif,) = json.loads(captured.out)["videos"]
    assert gif.endswith(".gif") and pathlib.Path(gif).parent == tmp_path / "gifs"
    from PIL import Image

    assert Image.open(gif).n_frames == 201


def test_eval_video_without_a_gl_backend_is_one_line_naming_what_was_tried(tiny_run, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "nonesuch")
    capsys.readouterr()
    assert main(["eval", str(tiny_run), "--episodes", "0", "--no-progress", "--video", str(tmp_path / "v")]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("torchrl-pql: error: cannot render: no MuJoCo OpenGL backend works here (MUJOCO_GL tried: nonesuch (")
    assert "install EGL (libegl1) or OSMesa (libosmesa6)" in err
    assert not (tmp_path / "v").exists()
    # a bad video setting fails before the run is loaded or evaluated
    assert main(["eval", str(tiny_run), "--no-progress", "--video", str(tmp_path / "v"), "--video-size", "8"]) == 2
    captured = capsys.readouterr()
    assert captured.err.strip().splitlines()[-1] == "torchrl-pql: error: video: episodes must be >= 1 and size >= 16 pixels, got 4 and 8"
    assert "eval:" not in captured.err and not (tmp_path / "v").exists()


def test_videos_during_training_change_nothing_the_run_learns(data_dir, tmp_path, capsys):
    from torchrl_pql._compat import RenderError, headless_mujoco_gl

    try:
        headless_mujoco_gl()
    except RenderError as err:
        pytest.skip(f"no OpenGL backend for MuJoCo here: {err}")
    npz = data_dir / "ogbench" / "cube-single-play-2ep-v0.npz"
    base = ["train", str(npz), "--data-dir", str(data_dir), *TINY, "--steps", "4", "--eval-episodes", "0", "--log-interval", "1"]
    assert main([*base, "--run-dir", str(tmp_path / "plain")]) == 0
    capsys.readouterr()
    assert main([*base, "--run-dir", str(tmp_path / "filmed"), "--video-interval", "2", "--video-size", "32",
                 "--logger", "tensorboard"]) == 0
    out = capsys.readouterr().out
    videos = sorted(p.name for p in (tmp_path / "filmed" / "videos").iterdir())
    assert videos == ["step-2_episode-0_success-0_return-200.0.mp4", "step-4_episode-0_success-0_return-200.0.mp4"]
    assert len(_frames(tmp_path / "filmed" / "videos" / videos[0])) == 201
    assert out.count("video: the TensorboardLogger needs moviepy.editor for videos") == 1  # said once, not per video
    plain, filmed = (json.loads((tmp_path / run / "metrics.json").read_text())["train"] for run in ("plain", "filmed"))
    losses = [[{k: v for k, v in row.items() if k.startswith("loss_")} for row in rows] for rows in (plain, filmed)]
    assert losses[0] == losses[1] and len(plain) == 4 and "loss_pde" in losses[0][0]


def test_the_best_evaluation_is_kept_past_the_rotation_and_eval_best_reads_it(data_dir, tmp_path, capsys, monkeypatch):
    from torchrl_pql import hooks

    real = hooks.scores
    made_up = {2: 50.0, 4: 10.0, 6: 0.0}  # an untrained policy scores 0% each time: the scores are set per step
    monkeypatch.setattr(hooks, "scores", lambda result, dataset: {**real(result, dataset), "success": made_up[int(result["eval/step"])]})
    run = tmp_path / "run"
    assert main(["train", str(data_dir / "ogbench" / "cube-single-play-2ep-v0.npz"), "--data-dir", str(data_dir),
                 "--run-dir", str(run), *TINY, "--steps", "6", "--eval-interval", "2", "--eval-episodes", "1",
                 "--checkpoint-interval", "2", "trainer.keep_last=1"]) == 0
    assert [(row["step"], row["success"]) for row in json.loads((run / "metrics.json").read_text())["eval"]] == list(made_up.items())
    kept = sorted(p.name for p in (run / "checkpoints").iterdir() if p.name.startswith("checkpoint-"))
    assert kept == ["checkpoint-000000000002", "checkpoint-000000000006"]  # the newest, and the best evaluation
    capsys.readouterr()
    for flags, step in (([], 6), (["--best"], 2)):
        assert main(["eval", str(run), "--episodes", "1", "--no-progress", *flags]) == 0
        result = json.loads(capsys.readouterr().out)
        assert (result["checkpoint"], result["step"]) == (f"checkpoint-{step:012d}", step)


# ----------------------------------------------------------------------------- files handed over by someone else


class _RunsCode:
    """A pickle that would create ``marker`` when unpickled: any test in which it exists has run foreign code."""

    def __init__(self, marker):
        self.marker = pathlib.Path(marker)

    def __reduce__(self):
        return pathlib.Path.touch, (self.marker,)


def _poison(checkpoint: pathlib.Path, marker: pathlib.Path) -> None:
    """Replaces the loss component's payload by ``_RunsCode`` and rewrites its sha256.json to match (a tamperer's file)."""
    import hashlib

    import torch

    [component] = [p for p in (checkpoint / "components").iterdir() if p.name.endswith("loss_module")]
    torch.save({"weights": _RunsCode(marker)}, component / "state.pt")
    data = (component / "state.pt").read_bytes()
    (component / "sha256.json").write_text(json.dumps({"state.pt": [len(data), hashlib.sha256(data).hexdigest()]}))


def test_a_checkpoint_that_would_run_code_is_not_loaded_and_the_older_one_is_used(data_dir, tmp_path, capsys):
    from torchrl_pql import load_policy
    from torchrl_pql.checkpoints import CheckpointDamaged

    run, marker = tmp_path / "run", tmp_path / "ran"
    assert main(["train", str(data_dir / "ogbench" / "cube-single-play-2ep-v0.npz"), "--data-dir", str(data_dir), "--run-dir",
                 str(run), *TINY, "--steps", "4", "--checkpoint-interval", "2", "--eval-episodes", "0", "--no-compile"]) == 0
    older, newest = sorted((run / "checkpoints").glob("checkpoint-*"))
    _poison(newest, marker)
    capsys.readouterr()
    assert main(["eval", str(run), "--episodes", "1", "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert f"checkpoint {newest} holds objects other than tensors and state: not loaded; trying the previous one" in captured.err
    assert json.loads(captured.out)["checkpoint"].endswith(older.name)
    _poison(older, marker)
    assert main(["eval", str(run), "--episodes", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err == f"torchrl-pql: error: checkpoint {newest} holds objects other than tensors and state: not loaded (nor is any older one)"
    with pytest.raises(CheckpointDamaged, match="holds objects other than tensors"):
        load_policy(run)
    assert main(["train", str(data_dir / "ogbench" / "cube-single-play-2ep-v0.npz"), "--data-dir", str(data_dir), "--run-dir",
                 str(run), *TINY, "--steps", "6", "--checkpoint-interval", "2", "--eval-episodes", "0", "--no-compile", "--resume"]) == 2
    assert "holds objects other than tensors" in capsys.readouterr().err
    assert not marker.exists()


def test_a_dataset_with_python_objects_is_named_and_not_loaded(data_dir, tmp_path, capsys):
    import numpy as np

    source = np.load(data_dir / "ogbench" / "cube-single-play-2ep-v0.npz")
    arrays = {key: source[key] for key in source.files}
    arrays["observations"] = np.array([_RunsCode(tmp_path / "ran")] * len(arrays["observations"]), dtype=object)
    path = tmp_path / "cube-single-play-handed-v0.npz"  # named as OGBench names its files
    np.savez(path, **arrays)
    assert main(["info", str(path)]) == 2
    err = capsys.readouterr().err
    assert err == f"torchrl-pql: error: {path}: key 'observations' holds Python objects (dtype object), which are not loaded\n"
    assert not (tmp_path / "ran").exists()


@pytest.mark.parametrize("change,named", [
    (lambda c: c.update(_target_="os.system"), "_target_: not known to torchrl_pql 0.1.0"),
    (lambda c: c["loss"].update(new_option=1), "loss.new_option: not known to torchrl_pql 0.1.0"),
    (lambda c: c["networks"].update(hidden_sizes="wide"), "networks.hidden_sizes: "),
    (lambda c: c["trainer"].update(steps=-3), "trainer.steps must be positive, got -3"),
])
def test_a_run_config_this_version_cannot_read_is_one_line_naming_the_file_and_key(tiny_run, tmp_path, capsys, change, named):
    import shutil

    from torchrl_pql import load_policy

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    saved = json.loads((run / "config.json").read_text())
    change(saved)
    (run / "config.json").write_text(json.dumps(saved))
    for argv in (["eval", str(run), "--episodes", "1", "--no-progress"], ["diagnose", str(run), "--batch", "8"]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"torchrl-pql: error: {run / 'config.json'}: ") and named in err and err.count("\n") == 1, err
    with pytest.raises(ValueError, match=named.replace("(", r"\(")):
        load_policy(run)


def test_the_command_hides_inductor_s_c_shim_notice_and_nothing_else_of_its_log(caplog):
    """The graph scope's compile tells, once per run, that the C++ wrapper calls the Beta sampler's
    ``_sample_dirichlet`` through its proxy executor: not the user's to act on. Other inductor warnings still show."""
    import logging

    from torchrl_pql.cli import quiet_third_party

    quiet_third_party()
    quiet_third_party()  # twice: one filter
    log = logging.getLogger("torch._inductor.ir")
    assert len([f for f in log.filters if getattr(f, "__name__", "") == "_no_c_shim_notice"]) == 1
    with caplog.at_level(logging.WARNING, logger="torch._inductor.ir"):
        log.warning("aten._sample_dirichlet.default is missing a c-shim implementation, using proxy executor as fallback")
        log.warning("another inductor warning")
    assert [r.getMessage() for r in caplog.records] == ["another inductor warning"]


def test_the_generator_s_workers_hide_glfw_s_missing_display_notice(monkeypatch):
    import warnings

    from torchrl_pql.data import generate

    def make(env_name):
        warnings.warn("(65550) b'X11: The DISPLAY environment variable is missing'", UserWarning)
        warnings.warn("a warning of the environment's own", UserWarning)
        return "env", "oracles"

    monkeypatch.setattr(generate, "_make_env_and_oracles", make)
    monkeypatch.setattr(generate, "_worker_env", None)  # put back after: _init_worker sets the worker's globals
    monkeypatch.setattr(generate, "_worker_oracles", None)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        generate._init_worker("cube-single-play-v0")
    assert [str(w.message) for w in seen] == ["a warning of the environment's own"]
