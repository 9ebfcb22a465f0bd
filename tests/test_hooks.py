"""PQL's stepper and hooks against what torchrl 0.15 does alone (torchrl_pql/hooks.py)."""
import pytest
from helpers import synthetic_dataset
from test_trainer import checkpoint_files, config
from torchrl.checkpoint import Checkpoint

from torchrl_pql.checkpoints import BestCheckpointRotation
from torchrl_pql.hooks import StepEvaluatorHook
from torchrl_pql.trainer import CHECKPOINTS, build_loss, make_trainer, train


class CountingEvaluator:
    """Stands in for torchrl's Evaluator: records the steps it is asked to evaluate."""

    def __init__(self):
        self.steps, self.pending = [], False

    def evaluate(self, weights=None, step=None):
        self.steps.append(step)
        return {"eval/reward": 0.0, "eval/episode_length": 1.0, "eval/step": step}

    def trigger_eval(self, weights=None, step=None):
        self.steps.append(step)
        return True

    def poll(self):
        return None

    def shutdown(self):
        pass


@pytest.mark.slow
def test_evaluations_are_scheduled_by_gradient_step_where_torchrls_hook_never_runs(tmp_path):
    from torchrl.trainers import EvaluatorHook

    data = synthetic_dataset()
    trainer = make_trainer(config(tmp_path / "torchrl", steps=6), data)
    torchrl_alone = CountingEvaluator()
    EvaluatorHook(torchrl_alone, every_frames=2).register(trainer)
    trainer.train()
    assert torchrl_alone.steps == [0]  # only its end-of-run call, at collected_frames == 0

    trainer = make_trainer(config(tmp_path / "ours", steps=7, logger="csv"), data)
    ours = CountingEvaluator()
    StepEvaluatorHook(lambda: ours, every_steps=2, last_step=7, synchronous=True, dataset=data,
                      history=trainer.train_log.history, log=lambda m: None).register(trainer)
    trainer.train()
    assert ours.steps == [2, 4, 6, 7]
    assert [r["step"] for r in trainer.train_log.history["eval"]] == [2, 4, 6, 7]
    logged = (tmp_path / "ours" / "logs" / "scalars" / "evaluation" / "reward.csv").read_text().split()
    assert [int(row.split(",")[0]) for row in logged] == [2, 4, 6, 7]  # torchrl's evaluation/<metric> names


def test_the_evaluation_hook_takes_a_factory_and_names_an_evaluator_given_instead(tmp_path):
    data = synthetic_dataset()
    with pytest.raises(TypeError, match="makes an Evaluator .one per evaluation., got CountingEvaluator"):
        StepEvaluatorHook(CountingEvaluator(), every_steps=2, last_step=4, synchronous=True, dataset=data, history={"eval": []})


def test_keep_best_keeps_the_best_evaluated_checkpoint(tmp_path):
    from torchrl.checkpoint import CheckpointRotation

    checkpoint = Checkpoint(run_state={"x": 1})
    with pytest.raises(KeyError, match="eval_score"):  # torchrl alone: every checkpoint needs the metric
        CheckpointRotation(tmp_path / "torchrl", keep_last=2, keep_best=("eval_score", "max")).save(checkpoint, step=1, metadata={})
    rotation = BestCheckpointRotation(tmp_path / "ours", keep_last=2, keep_best=("eval_score", "max"))
    for step, score in [(1, None), (2, 50.0), (3, None), (4, 10.0), (5, None)]:
        rotation.save(checkpoint, step=step, metadata={} if score is None else {"eval_score": score})
    assert [p.name[-1] for p in rotation.checkpoints()] == ["2", "4", "5"]
    assert rotation.best().name.endswith("2")


@pytest.mark.slow
def test_torchrls_rotation_alone_fails_on_a_truncated_newest_checkpoint(tmp_path):
    from torchrl.checkpoint import CheckpointError

    data = synthetic_dataset()
    train(config(tmp_path, steps=20), data)
    newest = checkpoint_files(tmp_path)[0]
    damaged = max((p for p in newest.rglob("*") if p.is_file() and "loss_module" in str(p)), key=lambda p: p.stat().st_size)
    damaged.write_bytes(damaged.read_bytes()[:1000])

    rotation = BestCheckpointRotation(tmp_path / CHECKPOINTS, keep_last=2)
    assert rotation.latest() == newest  # torchrl still picks the damaged one ...
    with pytest.raises(CheckpointError):  # ... and fails on it, where restore_latest falls back
        rotation.load_latest(Checkpoint(loss_module=build_loss(config(tmp_path), data)))


def test_torchrls_default_step_writes_nan_into_the_parameters_where_the_stepper_stops(tmp_path):
    import math
    import warnings

    import torch
    from torchrl.trainers import OptimizerHook

    from torchrl_pql.update import NonFiniteError

    poisoned = synthetic_dataset(reward=math.nan)
    trainer = make_trainer(config(tmp_path / "ours", steps=2), poisoned)
    before = {k: v.clone() for k, v in trainer.loss_module.state_dict().items()}
    with pytest.raises(NonFiniteError, match="step 1: loss 'loss_qvalue'"):
        trainer.train()
    assert all(torch.equal(before[k], v) for k, v in trainer.loss_module.state_dict().items())

    trainer = make_trainer(config(tmp_path / "torchrl", steps=2), poisoned)
    trainer.optimization_stepper = None  # torchrl alone: the optimizer hook its Trainer registers without a stepper
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        OptimizerHook(trainer.optimizer).register(trainer)
    trainer.train()
    params = trainer.loss_module.qvalue_network_params.flatten_keys().values()
    assert any(not torch.isfinite(p).all() for p in params)


def test_a_resume_evaluates_on_the_interval_it_is_given(tmp_path):
    from torchrl_pql.trainer import restore_latest

    data = synthetic_dataset()

    def run(steps, every, resume):
        trainer = make_trainer(config(tmp_path, steps=steps), data)
        evaluator = CountingEvaluator()
        StepEvaluatorHook(lambda: evaluator, every_steps=every, last_step=steps, synchronous=True, dataset=data,
                          history=trainer.train_log.history, log=lambda m: None).register(trainer)
        if resume:
            assert restore_latest(trainer.checkpoint, trainer.checkpoint_rotation, log=lambda m: None) is not None
        trainer.train()
        return evaluator.steps

    assert run(6, 4, resume=False) == [4, 6]
    assert run(12, 3, resume=True) == [9, 12]  # torchrl's restored schedule (next due 8) gave [8, 12]


def test_a_resume_at_the_last_step_does_not_evaluate_that_step_again(tmp_path):
    # A run stopped by a signal just after its last step's evaluation and checkpoint resumes at that
    # step with nothing to train: torchrl's hook forgets the step it triggered on a restore, and the
    # end-of-run evaluation ran again, adding a second row for the step.
    from torchrl_pql.trainer import restore_latest

    data = synthetic_dataset()

    def run(resume):
        trainer = make_trainer(config(tmp_path, steps=6), data)
        evaluator = CountingEvaluator()
        StepEvaluatorHook(lambda: evaluator, every_steps=3, last_step=6, synchronous=True, dataset=data,
                          history=trainer.train_log.history, log=lambda m: None).register(trainer)
        if resume:
            assert restore_latest(trainer.checkpoint, trainer.checkpoint_rotation, log=lambda m: None) is not None
            assert trainer.completed_steps == 6
        trainer.train()
        return evaluator.steps, [r["step"] for r in trainer.train_log.history["eval"]]

    assert run(resume=False) == ([3, 6], [3, 6])
    assert run(resume=True) == ([], [3, 6])


class LateEvaluator(CountingEvaluator):
    """An asynchronous evaluator whose result for ``last_step`` arrives only when waited for, after
    that step's checkpoint; earlier results arrive at the next poll."""

    def __init__(self, last_step):
        super().__init__()
        self.last_step, self.result = last_step, None

    def trigger_eval(self, weights=None, step=None):
        self.steps.append(step)
        self.pending, self.result = True, {"eval/reward": 0.0, "eval/episode_length": 1.0, "eval/step": step}
        return True

    def poll(self):
        if not self.pending or self.result["eval/step"] == self.last_step:
            return None
        return self.wait()

    def wait(self, timeout=None):
        self.pending = False
        return self.result


def test_a_resume_at_the_last_step_evaluates_it_when_its_checkpoint_has_no_result(tmp_path):
    from torchrl_pql.trainer import restore_latest

    data = synthetic_dataset()

    def run(resume):
        trainer = make_trainer(config(tmp_path, steps=6), data)
        evaluator = LateEvaluator(last_step=6)
        StepEvaluatorHook(lambda: evaluator, every_steps=3, last_step=6, synchronous=False, dataset=data,
                          history=trainer.train_log.history, log=lambda m: None).register(trainer)
        if resume:
            assert restore_latest(trainer.checkpoint, trainer.checkpoint_rotation, log=lambda m: None) is not None
            assert [r["step"] for r in trainer.train_log.history["eval"]] == [3]  # checkpointed before 6's result
        trainer.train()
        return evaluator.steps, [r["step"] for r in trainer.train_log.history["eval"]]

    assert run(resume=False) == ([3, 6], [3, 6])
    evaluated, rows = run(resume=True)
    assert rows == [3, 6] and evaluated == [6]


class SlowEvaluator(LateEvaluator):
    """Its last result takes longer than one ``wait`` timeout: the first wait returns nothing."""

    def __init__(self, last_step):
        super().__init__(last_step)
        self.late = 0

    def wait(self, timeout=None):
        if self.result["eval/step"] == self.last_step and not self.late:
            self.late += 1
            return None  # still running
        return super().wait(timeout)

    def evaluate(self, weights=None, step=None):
        assert not self.pending, "a blocking evaluation while the asynchronous one still runs"
        return super().evaluate(weights, step)


def test_the_last_asynchronous_evaluation_is_waited_for_however_long_it_takes(tmp_path):
    data = synthetic_dataset()
    trainer = make_trainer(config(tmp_path, steps=6), data)
    evaluator, messages = SlowEvaluator(last_step=6), []
    StepEvaluatorHook(lambda: evaluator, every_steps=3, last_step=6, synchronous=False, dataset=data, history=trainer.train_log.history,
                      log=messages.append, wait_at_end_timeout=0.01).register(trainer)
    trainer.train()
    assert evaluator.steps == [3, 6] and evaluator.late == 1  # no second evaluation of step 6 beside the first
    assert [r["step"] for r in trainer.train_log.history["eval"]] == [3, 6]
    assert "waiting for the evaluation of step 6" in messages


def test_a_pql_trainer_without_a_rotation_is_made(tmp_path):
    from torchrl.checkpoint import Checkpoint

    data = synthetic_dataset()
    built = make_trainer(config(tmp_path, steps=2), data)
    kwargs = dict(update=built.optimization_stepper.update, train_log=built.train_log, loss_module=built.loss_module,
                  optimizer=built.optimizer, replay_buffer=built.replay_buffer, offline_steps=2, batch_size=32,
                  target_net_updater=built.target_net_updater.updater, enable_logging=False)
    from torchrl_pql.trainer import PQLTrainer

    assert PQLTrainer(**kwargs).checkpoint_metadata is None  # torchrl takes metadata only with a rotation
    with_rotation = PQLTrainer(**kwargs, checkpoint=Checkpoint(), checkpoint_rotation=built.checkpoint_rotation)
    assert with_rotation.checkpoint_metadata is PQLTrainer.step_and_score


def test_a_copy_of_the_stop_signal_is_not_an_interrupt():
    """A signal to a local sweep's process group reaches a run twice within milliseconds (directly and
    through submitit's controller); torchrl alone takes the copy as "interrupt now", before the checkpoint."""
    import os
    import signal
    import time

    from torchrl.checkpoint import StopOnSignal as TorchRLStopOnSignal

    from torchrl_pql.signals import StopOnSignal

    with pytest.raises(KeyboardInterrupt, match="twice"), TorchRLStopOnSignal():
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGTERM)
    requests = []
    with StopOnSignal((signal.SIGINT, signal.SIGTERM, signal.SIGUSR2), on_request=requests.append, copy_window_s=0.5) as stop:
        os.kill(os.getpid(), signal.SIGTERM)
        os.kill(os.getpid(), signal.SIGINT)  # submitit's controller forwards a SIGINT when it is interrupted
        assert stop.signal_name == "SIGTERM" and requests == ["SIGTERM"]
        time.sleep(0.6)
        os.kill(os.getpid(), signal.SIGUSR2)  # a scheduler's pre-emption warning after its SIGTERM: never "now"
        with pytest.raises(KeyboardInterrupt, match="SIGTERM twice"):  # a second SIGTERM after the window still means "now"
            os.kill(os.getpid(), signal.SIGTERM)
    assert stop.received == ["SIGTERM", "SIGINT", "SIGUSR2", "SIGTERM"] and requests == ["SIGTERM"]
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_a_stop_asked_of_the_outer_handler_carries_into_a_nested_one():
    """A sweep's job handles signals around its runs; one that arrives while a run loads its data must
    stop that run's trainer (a nested handler) before its first step, not after its whole budget."""
    import os
    import signal

    from torchrl_pql.signals import StopOnSignal

    with StopOnSignal() as outer:
        os.kill(os.getpid(), signal.SIGTERM)
        requests = []
        with StopOnSignal(on_request=requests.append) as inner:
            assert inner.requested and requests == ["SIGTERM"]
        assert signal.getsignal(signal.SIGTERM) is outer
    with StopOnSignal() as outer, StopOnSignal() as inner:
        assert not inner.requested
