"""The trainer's guarantees (torchrl FQLTrainer + PQL's hooks): exact resume, atomic and
verified checkpoints, non-finite values stop the run, signals checkpoint, large lambda stays finite."""
import math
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest
import torch
from helpers import synthetic_dataset
from torchrl.checkpoint import Checkpoint

from torchrl_pql.config import PQLConfig, apply, leaves
from torchrl_pql.trainer import CHECKPOINTS, BestCheckpointRotation, Interrupted, NonFiniteError, make_trainer, restore_latest, train

# the short names users type as flags (steps, lr, compile, ...) -> dotted config paths
SHORT = {(f.metadata["flag"] or f.name).replace("-", "_"): path for path, f in leaves()}


def config(run_dir, **kw):
    base = {
        "data.dataset": "synthetic", "networks.hidden_sizes": [16, 16], "data.batch_size": 32, "trainer.steps": 20,
        "eval.episodes": 0, "logger.interval": 1, "trainer.checkpoint_interval": 10, "trainer.run_dir": str(run_dir),
        "logger.progress": False, "loss.alpha": 10.0,
    }
    return apply(PQLConfig(), {**base, **{SHORT.get(k, k): v for k, v in kw.items()}})


def checkpoint_files(run_dir):
    """Checkpoints of a run, newest first."""
    return list(reversed(BestCheckpointRotation(run_dir / CHECKPOINTS, keep_last=2).checkpoints()))


def load_latest_checkpoint(run_dir, log=print):
    """The newest readable checkpoint's step and loss state, through the trainer's restore."""
    import json

    from helpers import synthetic_dataset

    from torchrl_pql.config import from_dict
    from torchrl_pql.trainer import build_loss

    loss = build_loss(from_dict(json.loads((run_dir / "config.json").read_text())), synthetic_dataset())
    path = restore_latest(Checkpoint(loss_module=loss), BestCheckpointRotation(run_dir / CHECKPOINTS, keep_last=2), log=log)
    if path is None:
        return None
    return {"step": Checkpoint.manifest(path)["metadata"]["step"], "loss": loss.state_dict(), "path": path}


def test_resume_reproduces_the_uninterrupted_run(tmp_path):
    data = synthetic_dataset()
    full = train(config(tmp_path / "full"), data)
    train(config(tmp_path / "split", steps=10), data)
    resumed = train(config(tmp_path / "split", steps=20), data, resume=True)
    assert [r["step"] for r in resumed["train"]] == list(range(1, 21))
    for a, b in zip(full["train"][10:], resumed["train"][10:]):
        for key in ("loss_flow", "loss_pde", "loss_actor", "loss_qvalue", "grad_norm"):
            assert a[key] == b[key], (a["step"], key)
    final_a = load_latest_checkpoint(tmp_path / "full")["loss"]
    final_b = load_latest_checkpoint(tmp_path / "split")["loss"]
    assert all(torch.equal(final_a[k], final_b[k]) for k in final_a)


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_a_resumed_runs_evaluations_are_the_uninterrupted_runs(tmp_path, monkeypatch, mode):
    # One Evaluator for the whole run carried its environment's and noise's RNG from one evaluation to the next, and a
    # resume started them again: the same weights scored otherwise after a resume. Each evaluation now starts from the
    # run's seed, so its episodes depend on the weights alone.
    from helpers import create_minari_dataset

    from torchrl_pql.data.minari import load_minari
    from torchrl_pql.evaluate import evaluate
    from torchrl_pql.trainer import build_loss

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "datasets"))
    create_minari_dataset(tmp_path / "datasets", "pqltest/pendulum/eval-v0", episodes=2, steps=30)
    pendulum = load_minari("pqltest/pendulum/eval-v0", root=tmp_path / "torchrl", download=False)
    every = {"eval.episodes": 2, "eval.interval": 2, "trainer.checkpoint_interval": 2, "eval.mode": mode}
    full = train(config(tmp_path / "full", steps=6, **every), pendulum)
    train(config(tmp_path / "split", steps=4, **every), pendulum)
    resumed = train(config(tmp_path / "split", steps=6, **every), pendulum, resume=True)
    if mode == "sync":
        assert [r["step"] for r in resumed["eval"]] == [2, 4, 6]
        assert resumed["eval"] == full["eval"]
        assert len({r["return"] for r in full["eval"]}) == 3  # the returns tell the evaluations apart
    else:  # an evaluation still running when the next falls due skips that one: compare the steps both evaluated
        rows = [{r["step"]: r for r in run["eval"]} for run in (full, resumed)]
        common = rows[0].keys() & rows[1].keys()
        assert 6 in common and all(rows[0][step] == rows[1][step] for step in common)
    loss = build_loss(config(tmp_path / "full", steps=6, **every), pendulum)  # the last step's weights score as logged
    restore_latest(Checkpoint(loss_module=loss), BestCheckpointRotation(tmp_path / "full" / CHECKPOINTS, keep_last=2))
    assert evaluate(loss.actor_network, pendulum, episodes=2, seed=0)["return"] == full["eval"][-1]["return"]


def test_corrupt_checkpoint_falls_back_to_the_previous(tmp_path):
    data = synthetic_dataset()
    train(config(tmp_path, steps=20), data)
    files = checkpoint_files(tmp_path)
    assert [f.name for f in files] == ["checkpoint-000000000020", "checkpoint-000000000010"]
    damaged = max((p for p in files[0].rglob("*") if p.is_file() and "loss_module" in str(p)), key=lambda p: p.stat().st_size)
    damaged.write_bytes(damaged.read_bytes()[:1000])  # truncated
    messages = []
    payload = load_latest_checkpoint(tmp_path, log=messages.append)
    assert payload["step"] == 10
    assert "checkpoint-000000000020" in messages[0] and "corrupt or truncated" in messages[0]
    resumed = train(config(tmp_path, steps=12), data, resume=True, log=messages.append)
    assert resumed["train"][-1]["step"] == 12


def test_atomic_write_keeps_the_old_file_on_a_crash(tmp_path):
    # torchrl's Checkpoint stages a save and renames it into place: a crash mid-save leaves the old one.
    class Crashing(torch.nn.Linear):
        crash = False

        def state_dict(self, *args, **kwargs):
            if self.crash:
                raise OSError("disk full")
            return super().state_dict(*args, **kwargs)

    module = Crashing(2, 1)
    rotation = BestCheckpointRotation(tmp_path, keep_last=2)
    # components are written in name order: "a_first" is on disk when "model" crashes
    checkpoint = Checkpoint(a_first=torch.nn.Linear(64, 64), model=module, run_state={"step": 1})
    first = rotation.save(checkpoint, step=1, metadata={"step": 1})
    module.crash = True
    with pytest.raises(OSError, match="disk full"):
        rotation.save(checkpoint, step=2, metadata={"step": 2})
    assert rotation.checkpoints() == (first,) and not [p for p in tmp_path.iterdir() if p != first]
    module.crash = False
    restored = Crashing(2, 1)
    Checkpoint(model=restored).load(first, components=["model"])
    assert torch.equal(restored.weight, module.weight)


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(tmp_path):
    train(config(tmp_path, steps=10), synthetic_dataset())
    poisoned = synthetic_dataset(reward=math.nan)
    with pytest.raises(NonFiniteError, match=r"step 11: loss 'loss_qvalue'"):
        train(config(tmp_path, steps=20), poisoned, resume=True)
    payload = load_latest_checkpoint(tmp_path)
    assert payload["step"] == 10
    assert all(torch.isfinite(v).all() for v in payload["loss"].values() if v.is_floating_point())
    assert [f.name for f in checkpoint_files(tmp_path)] == ["checkpoint-000000000010"]


@pytest.mark.slow
def test_large_jacobian_weights_stay_finite_and_shrink_the_jacobian(tmp_path):
    final = {}
    for weight in (0.015, 1.0, 10.0):
        metrics = train(config(tmp_path / str(weight), steps=300, jacobian_weight=weight, log_interval=50, lr=1e-3),
                        synthetic_dataset())
        for row in metrics["train"]:
            assert all(math.isfinite(v) for v in row.values()), (weight, row)
        final[weight] = metrics["train"][-1]["jacobian_norm_sq"]
    assert final[0.015] > final[1.0] > final[10.0], final  # the larger lambda, the smaller ||J||^2 after the same steps


def test_unknown_compile_mode_is_named(tmp_path):
    with pytest.raises(ValueError, match="compile_mode must be one of .* got 'fast'"):
        train(config(tmp_path, compile=True, compile_mode="fast"), synthetic_dataset())


def test_invalid_config_fails_before_training(tmp_path):
    with pytest.raises(ValueError, match="variant"):
        train(config(tmp_path, variant="bogus"), synthetic_dataset())
    with pytest.raises(ValueError, match="batch_size"):
        train(config(tmp_path, batch_size=0), synthetic_dataset())
    with pytest.raises(ValueError, match="device 'gpu0'"):
        train(config(tmp_path, device="gpu0"), synthetic_dataset())
    with pytest.raises(ValueError, match="trainer.run_dir is not set"):
        train(config(tmp_path, **{"trainer.run_dir": None}), synthetic_dataset())
    with pytest.raises(ValueError, match="trainer.run_dir is not set"):
        make_trainer(config(tmp_path, **{"trainer.run_dir": None}), synthetic_dataset())


def wait_for(path, timeout=120):
    """Polls until ``path`` exists (a run's first log file means training has started)."""
    deadline = time.monotonic() + timeout
    while not path.exists():
        assert time.monotonic() < deadline, f"{path} did not appear in {timeout} s"
        time.sleep(0.1)


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signals_write_a_checkpoint(tmp_path, sig):
    script = (
        "import sys; sys.path.insert(0, %r)\n"
        "from helpers import synthetic_dataset\n"
        "from test_trainer import config\n"
        "from torchrl_pql.trainer import train, Interrupted\n"
        "cfg = config(%r, hidden_sizes=[16], steps=10**7, log_interval=1, checkpoint_interval=10**6)\n"
        "print('started', flush=True)\n"
        "try:\n    train(cfg, synthetic_dataset())\nexcept Interrupted as e:\n    print('interrupted', e, flush=True); sys.exit(130)\n"
    ) % (os.path.dirname(__file__), str(tmp_path))
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        wait_for(tmp_path / "logs" / "scalars" / "train" / "loss_flow.csv")  # training has taken a step
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=60)
    finally:  # a 10^7-step run is not left behind
        proc.kill()
        proc.wait(timeout=60)
    assert out.startswith("started") and proc.returncode == 130, out
    assert signal.Signals(sig).name in out
    payload = load_latest_checkpoint(tmp_path)
    assert payload is not None and payload["step"] > 0


def test_a_stop_asked_before_training_stops_it_before_its_first_step(tmp_path):
    """A sweep's job handles signals around its runs (sweep.SweepJob); one that came while a run
    loaded its data stops the run's trainer at once, with a checkpoint, not after its budget."""
    from torchrl_pql.signals import StopOnSignal

    with StopOnSignal():
        os.kill(os.getpid(), signal.SIGTERM)
        with pytest.raises(Interrupted, match="SIGTERM at step 0; checkpoint"):
            train(config(tmp_path, steps=10**6, checkpoint_interval=10**6), synthetic_dataset())
    payload = load_latest_checkpoint(tmp_path)
    assert payload is not None and payload["step"] == 0  # the loop stops before its first batch


def _wandb_history(path) -> list[dict]:
    """The history rows of an offline ``.wandb`` file: a LevelDB-style log (a 7-byte file header,
    32 KiB blocks of records with a 7-byte header: checksum, length, type; full/first/middle/last)
    of wandb's protobuf ``Record`` messages."""
    import json
    import struct

    from wandb.proto import wandb_internal_pb2

    data, block, position, payload, rows = path.read_bytes(), 32768, 7, b"", []
    assert data[:4] == b":W&B"
    while position + 7 <= len(data):
        if block - position % block < 7:  # a block's tail too short for a header is padding
            position += block - position % block
            continue
        _, length, kind = struct.unpack("<IHB", data[position:position + 7])
        payload += data[position + 7:position + 7 + length]
        position += 7 + length
        if kind in (1, 4):  # a full record, or the last piece of one
            record = wandb_internal_pb2.Record()
            record.ParseFromString(payload)
            payload = b""
            if record.WhichOneof("record_type") == "history":
                rows.append({"/".join(item.nested_key) or item.key: json.loads(item.value_json) for item in record.history.item})
    return rows


def logged_scalars(run_dir, kind) -> dict:
    """``{(key, step): value}`` of what the run's logger wrote, read back from its files."""
    if kind == "csv":
        scalars = {}
        for path in (run_dir / "logs" / "scalars" / "train").glob("*.csv"):
            for line in path.read_text().splitlines():
                step, value = line.split(",")
                scalars[f"train/{path.stem}", int(step)] = float(value)
        return scalars
    if kind == "tensorboard":
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

        [events] = run_dir.rglob("events.out.tfevents*")
        reader = EventAccumulator(str(events))
        reader.Reload()
        return {(tag, e.step): e.value for tag in reader.Tags()["scalars"] for e in reader.Scalars(tag)}
    [history] = run_dir.rglob("*.wandb")  # torchrl's wandb logger logs each scalar with its "train/step"
    return {(key, int(row["train/step"])): value for row in _wandb_history(history)
            for key, value in row.items() if key.startswith("train/") and key != "train/step"}


@pytest.mark.parametrize("kind", ["csv", "wandb", "tensorboard"])
def test_loggers_write_offline(tmp_path, kind, monkeypatch):
    # Each backend's files hold every value of every log row (steps 2 and 4), read back from them
    # (tensorboard stores float32).
    monkeypatch.setenv("WANDB_SILENT", "true")
    monkeypatch.delenv("WANDB_MODE", raising=False)
    metrics = train(config(tmp_path, steps=4, log_interval=2, logger=kind), synthetic_dataset())
    expected = {(f"train/{key}", row["step"]): value for row in metrics["train"] for key, value in row.items() if key != "step"}
    assert [row["step"] for row in metrics["train"]] == [2, 4] and ("train/loss_pde", 4) in expected
    logged = logged_scalars(tmp_path, kind)
    assert logged.keys() == expected.keys()
    for key, value in expected.items():
        assert logged[key] == pytest.approx(value, rel=1e-6 if kind == "tensorboard" else 1e-12), key
    if kind == "wandb":
        assert "WANDB_MODE" not in os.environ  # offline by default; the process environment is restored


def break_the_third_gradient_norm(monkeypatch) -> dict:
    """From now on the third gradient norm taken is infinite; returns the call count."""
    real, calls = torch.nn.utils.get_total_norm, {"n": 0}

    def norm_that_breaks(grads):
        calls["n"] += 1
        return torch.tensor(float("inf")) if calls["n"] == 3 else real(grads)

    monkeypatch.setattr(torch.nn.utils, "get_total_norm", norm_that_breaks)
    return calls


def test_non_finite_gradient_stops_before_the_update(tmp_path, monkeypatch):
    train(config(tmp_path, steps=10), synthetic_dataset())
    before = load_latest_checkpoint(tmp_path)["loss"]
    break_the_third_gradient_norm(monkeypatch)
    with pytest.raises(NonFiniteError, match=r"step 13: 'gradient norm' is \[inf\]"):
        train(config(tmp_path, steps=20), synthetic_dataset(), resume=True)
    after = load_latest_checkpoint(tmp_path)
    assert after["step"] == 10 and all(torch.equal(before[k], after["loss"][k]) for k in before)


def test_compile_failure_falls_back_to_eager(tmp_path, monkeypatch):
    # A machine where inductor cannot build (no C++ compiler) still trains: eagerly, with a warning.
    # torch.compile (scopes "update" and "loss") and inductor called directly (scope "graph", the default) both break.
    import torch._inductor

    def broken_compile(module, **kwargs):
        def call(*args, **kw):
            raise torch._dynamo.exc.BackendCompilerFailed("inductor", RuntimeError("no C++ compiler"), None)
        return call

    def broken_inductor(gm, example_inputs, options=None):
        raise RuntimeError("no C++ compiler")

    data = synthetic_dataset()
    eager = train(config(tmp_path / "eager", steps=5), data)
    monkeypatch.setattr(torch, "compile", broken_compile)
    monkeypatch.setattr(torch._inductor, "compile", broken_inductor)
    messages = []
    fallback = train(config(tmp_path / "compiled", steps=5, compile=True), data, log=messages.append)
    assert any("torch.compile failed" in m and "no C++ compiler" in m for m in messages)
    assert [r["loss_flow"] for r in fallback["train"]] == [r["loss_flow"] for r in eager["train"]]


@pytest.mark.slow
@pytest.mark.parametrize("mode,scope", [("default", "loss"), ("reduce-overhead", "update")])  # CUDA graphs are skipped on CPU
def test_compiled_training_runs(tmp_path, mode, scope):
    # Compiled as eager: with eager's random draws (fallback_random) and the exact shared-time
    # penalty, which draws nothing beyond the flow term's noise and time, the first update's flow
    # terms are eager's. (The actor's and critic's noise is drawn in another order in compiled
    # code, so their terms, and every later step, differ from eager's draw for draw.)
    import torch._inductor.config as inductor_config

    penalty = {"loss.jacobian_regularizer.estimator": "exact", "loss.jacobian_regularizer.time": "shared"}
    eager = train(config(tmp_path / "eager", steps=3, **penalty), synthetic_dataset())["train"]
    messages = []
    with inductor_config.patch(fallback_random=True):
        metrics = train(config(tmp_path / "compiled", steps=3, compile=True, compile_mode=mode, compile_scope=scope, **penalty),
                        synthetic_dataset(), log=messages.append)
    assert not any("torch.compile failed" in m for m in messages), messages  # compiled, not the eager fallback
    assert [r["step"] for r in metrics["train"]] == [1, 2, 3]
    assert all(math.isfinite(v) for r in metrics["train"] for v in r.values())
    for key in ("loss_flow", "loss_pde", "jacobian_norm_sq", "time_weight"):
        assert metrics["train"][0][key] == pytest.approx(eager[0][key], rel=1e-5), key


@pytest.mark.slow
@pytest.mark.skipif(not torch.set_flush_denormal(False), reason="this CPU cannot flush denormals")
def test_denormals_are_flushed_on_every_thread_when_set_first(tmp_path):
    # torch's threads copy the setting when they start: set first, it covers all of them.
    code = (
        "import torch\n"
        "from torchrl_pql.process import denormal_flush_coverage, flush_denormals\n"
        "torch.set_num_threads(2)\n"
        "flush_denormals()\n"
        "print(denormal_flush_coverage())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert float(out.stdout.split()[-1]) == 1.0


def test_training_flushes_denormals_unless_told_not_to(tmp_path, monkeypatch):
    import torchrl_pql.process as process

    calls = []
    monkeypatch.setattr(process, "flush_denormals", lambda: calls.append(1) or 1.0)
    train(config(tmp_path / "on", steps=2), synthetic_dataset())
    assert calls == [1]
    train(config(tmp_path / "off", steps=2, flush_denormal=False), synthetic_dataset())
    assert calls == [1]


@pytest.mark.skipif(not torch.set_flush_denormal(False), reason="this CPU cannot flush denormals")
def test_training_restores_the_callers_denormal_setting(tmp_path):
    from torchrl_pql.process import denormals_flushed

    torch.set_flush_denormal(False)
    train(config(tmp_path, steps=2), synthetic_dataset())
    assert not denormals_flushed()
    torch.set_flush_denormal(True)
    train(config(tmp_path / "on", steps=2), synthetic_dataset())
    assert denormals_flushed()
    torch.set_flush_denormal(False)


def test_jacobian_warmup_ramps_lambda_from_zero_and_resumes_on_schedule(tmp_path):
    data = synthetic_dataset()
    ramp = {"loss.jacobian_regularizer.warmup_steps": 10}
    history = train(config(tmp_path / "full", steps=14, **ramp), data)["train"]
    for row in history:  # update k (1-based) uses lambda (k - 1) / 10, per coordinate
        expected = 0.015 / 3 * min(1.0, (row["step"] - 1) / 10)
        assert row["loss_pde"] == pytest.approx(expected * row["jacobian_norm_sq"], rel=1e-5, abs=1e-12)
    assert history[0]["loss_pde"] == 0.0 and history[0]["jacobian_norm_sq"] > 0
    train(config(tmp_path / "split", steps=10, **ramp), data)
    resumed = train(config(tmp_path / "split", steps=14, **ramp), data, resume=True)["train"]
    assert [r["loss_pde"] for r in resumed[10:]] == [r["loss_pde"] for r in history[10:]]
    constant = train(config(tmp_path / "paper", steps=2), data)["train"]
    assert constant[0]["loss_pde"] == pytest.approx(0.015 / 3 * constant[0]["jacobian_norm_sq"], rel=1e-5)


def test_the_trainer_takes_one_polyak_step_per_update(tmp_path):
    # make_update steps the target critics itself; torchrl's SACTrainer would step them again after
    # every update (PQLTrainer gives it a stand-in): after one update the targets are exactly
    # (1 - tau) of their start plus tau of the updated critics, not a second lerp of that.
    cfg = config(tmp_path, steps=1, tau=0.25)
    trainer = make_trainer(cfg, synthetic_dataset())
    loss = trainer.loss_module
    start = loss.target_qvalue_network_params.clone()
    trainer.train()
    expected = start.apply(lambda t, p: t.lerp(p, 0.25), loss.qvalue_network_params.data)
    assert (loss.target_qvalue_network_params.data == expected).all()
    twice = expected.apply(lambda t, p: t.lerp(p, 0.25), loss.qvalue_network_params.data)
    assert not (loss.target_qvalue_network_params.data == twice).all()


def test_a_fault_between_log_rows_is_named_at_the_next_row_and_never_saved(tmp_path, monkeypatch):
    # Rows every 5 steps, checkpoints every 10: an infinite gradient norm at step 13 is read at
    # step 15's row, which names step 13; no row from step 13 on is kept and no checkpoint after 10.
    run = config(tmp_path, steps=10, log_interval=5)
    train(run, synthetic_dataset())
    before = load_latest_checkpoint(tmp_path)["loss"]
    calls = break_the_third_gradient_norm(monkeypatch)
    with pytest.raises(NonFiniteError, match=r"step 13: 'gradient norm' is \[inf\].*after step 12"):
        train(config(tmp_path, steps=20, log_interval=5), synthetic_dataset(), resume=True)
    assert calls["n"] == 5  # steps 11-15 ran; the row of step 15 read the record
    after = load_latest_checkpoint(tmp_path)
    assert after["step"] == 10 and all(torch.equal(before[k], after["loss"][k]) for k in before)
    assert [f.name for f in checkpoint_files(tmp_path)] == ["checkpoint-000000000010"]


def test_a_checkpoint_of_release_0_1_0_resumes_exactly(tmp_path):
    """``tests/fixtures/run-0.1.0`` is a 10-step run (eager, one thread) written by release 0.1.0,
    with the losses of steps 11-20 of the same run uninterrupted: a refactor that changes the
    checkpoint's layout, a component's name or the random stream breaks this."""
    import json
    import shutil

    fixture = pathlib.Path(__file__).parent / "fixtures" / "run-0.1.0"
    run = shutil.copytree(fixture, tmp_path / "run")
    logs = []
    resumed = train(config(run, compile=False, threads=1), synthetic_dataset(), resume=True, log=logs.append)
    assert any(line.startswith(f"resumed {run} at step 10 (checkpoint-000000000010)") for line in logs), logs
    expected = json.loads((fixture / "uninterrupted.json").read_text())
    assert [r["step"] for r in resumed["train"]] == list(range(1, 21))
    assert resumed["train"][:10] == json.loads((fixture / "metrics.json").read_text())["train"]  # the checkpointed history
    for want, got in zip(expected, resumed["train"][10:], strict=True):
        assert got["step"] == want["step"]
        for key in ("loss_flow", "loss_pde", "loss_actor", "loss_qvalue"):
            assert got[key] == pytest.approx(want[key], rel=1e-5, abs=1e-7), (got["step"], key)


def test_training_leaves_the_global_generators_and_the_thread_count_as_it_found_them(tmp_path):
    import random

    import numpy as np

    np.random.seed(7), random.seed(7), torch.manual_seed(7)
    expected = np.random.rand(), random.random(), torch.rand(()).item()
    np.random.seed(7), random.seed(7), torch.manual_seed(7)
    threads = torch.get_num_threads()
    train(config(tmp_path, steps=2, threads=threads + 1), synthetic_dataset())  # seeds all three with trainer.seed inside
    assert (np.random.rand(), random.random(), torch.rand(()).item()) == expected
    assert torch.get_num_threads() == threads
