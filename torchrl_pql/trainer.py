"""PQL through torchrl's ``OfflineToOnlineTrainer`` (``FQLTrainer``'s base): dataset -> replay buffer -> PQLLoss ->
optimizer -> evaluation -> logs, then optionally online fine-tuning (collector -> replay buffer,
``torchrl_pql.online``).

The loop, checkpoints (``torchrl.checkpoint``), RNG capture (``GlobalRNGState``, CUDA included), signal handling
(``stop_on_signal``) and the online phase's collection are torchrl's; this module builds the pieces from a
:class:`~torchrl_pql.config.PQLConfig` and adds PQL's stepper and hooks (``torchrl_pql.hooks``).
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import pathlib
import random

from torchrl_pql.extras import require

require("train", "torchrl_pql.trainer")

import numpy as np
import torch
from hydra.utils import instantiate
from torchrl.objectives import SoftUpdate
from torchrl.objectives.utils import TargetNetUpdater
from torchrl.trainers import OptimizationStepper
from torchrl.trainers.algorithms import OfflineToOnlineTrainer

from torchrl_pql.checkpoints import BestCheckpointRotation, CheckpointWriteError, VerifiedCheckpoint, ensure_space, restore_latest
from torchrl_pql.config import PQLConfig, to_dict, validate
from torchrl_pql.data import OfflineDataset
from torchrl_pql.evaluate import make_evaluator, make_torchrl_env
from torchrl_pql.hooks import StepEvaluatorHook, TrainLog, VideoHook
from torchrl_pql.loss import PQLLoss
from torchrl_pql.networks import make_pql_networks
from torchrl_pql.online import collector_factory, make_replay_buffer
from torchrl_pql.process import run_state
from torchrl_pql.rundir import RunExists, check_resume, hold
from torchrl_pql.signals import STOP_SIGNALS, Interrupted, StopOnSignal
from torchrl_pql.update import NonFiniteError, Update, make_update

CHECKPOINTS = "checkpoints"  # the rotation directory inside a run directory


def build_loss(cfg: PQLConfig, dataset: OfflineDataset) -> PQLLoss:
    flow, actor, critics = make_pql_networks(
        dataset.observation_dim,
        dataset.action_dim,
        num_qvalue_nets=cfg.loss.num_qvalue_nets,
        device=cfg.trainer.device,
        **dataclasses.asdict(cfg.networks),
    )
    # the loss config's own target (config.make_pql_loss), as a Hydra application builds it
    return instantiate(cfg.loss, flow_policy=flow, actor_network=actor, qvalue_network=critics)


def build_optimizer(cfg: PQLConfig, loss: PQLLoss) -> torch.optim.Optimizer:
    """Adam or AdamW; the fused kernel on CPU and CUDA (same update rule, one pass over the parameters,
    and a non-finite step skipped on the device); capturable for CUDA graphs."""
    cls = torch.optim.AdamW if cfg.optim.name == "adamw" else torch.optim.Adam
    fused = torch.device(cfg.trainer.device).type in ("cpu", "cuda")
    return cls(loss.parameters(), lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay, fused=fused or None,
               capturable=cfg.trainer.cudagraphs)


class PQLTrainer(OfflineToOnlineTrainer):
    """torchrl's ``OfflineToOnlineTrainer`` whose optimization step is one :func:`~torchrl_pql.update.make_update` call
    (:class:`~UpdateStepper`), with PQL's log rows (``train_log``), step-scheduled evaluation (``evaluation``), the
    penalty's warm-up following the step, and the compiled update built before the first step.

    Every other argument is ``OfflineToOnlineTrainer``'s. Checkpoints carry the step and, when that step was evaluated,
    its score (``eval_score``, for ``BestCheckpointRotation``'s ``keep_best``). Five gaps of torchrl 0.15, each closed
    here in one place:

    - ``OfflineToOnlineTrainer`` takes no ``optimization_stepper`` argument (its base ``Trainer`` does): the stepper is
      set after construction (upstream: pass it through);
    - ``SACTrainer`` runs ``target_net_updater.step()`` after every step, with no way for a stepper that updates the
      targets itself to say so: the trainer holds a :class:`TargetUpdatedInStep` (upstream: let a stepper declare that
      it updates the targets);
    - a checkpoint is written only after the stepper has read the device's record of non-finite steps
      (:meth:`save_trainer`; upstream: a ``pre_save`` hook stage);
    - ``request_stop`` keeps its reason private: :attr:`stop_reason` is it, ``None`` while training goes on (upstream: a
      public ``stop_reason``);
    - ``stop_on_signal`` takes any second signal as "interrupt now", even the copy of the first that a signal to a local
      sweep's process group brings: :meth:`stop_on_signal` uses :class:`~torchrl_pql.signals.StopOnSignal`, which takes
      a signal within 5 s of the first as a copy (upstream: a window in ``StopOnSignal``).
    """

    def __init__(self, *, update: Update, train_log: TrainLog, evaluation: StepEvaluatorHook | None = None,
                 video: VideoHook | None = None, precompile: bool = False, log=print, **kwargs) -> None:
        target = kwargs.pop("target_net_updater")
        if kwargs.get("checkpoint_rotation") is not None:  # torchrl takes metadata only with a rotation
            kwargs.setdefault("checkpoint_metadata", PQLTrainer.step_and_score)
        # No optimizer for torchrl's constructor: it would register an OptimizerHook that the stepper makes dead (and
        # warns about it). The trainer still holds and checkpoints it: torchrl reads ``self.optimizer`` at each save.
        optimizer = kwargs.pop("optimizer")
        super().__init__(target_net_updater=TargetUpdatedInStep(target), optimizer=None, **kwargs)
        self.optimizer, self.stop_reason = optimizer, None
        self.train_log, self.evaluation = train_log, evaluation
        total = kwargs.get("offline_steps", 0) + kwargs.get("total_frames", 0)
        self.optimization_stepper = UpdateStepper(update, check_every=train_log.interval, last_step=total)
        self.optimization_stepper.register(self)
        train_log.register(self)
        for hook in (evaluation, video):
            if hook is not None:
                hook.register(self)
        regularizer = getattr(self.loss_module, "jacobian_regularizer", None)
        if regularizer is not None and regularizer.warmup_steps:  # lambda follows the step, also after a resume
            self.register_op("setup", lambda: regularizer.set_progress(self.completed_steps))
            self.register_op("post_optim", lambda: regularizer.set_progress(self.completed_steps))
        if precompile:
            self.register_op("setup", lambda: self.precompile(update, log))

    def request_stop(self, reason: str | None = None) -> None:
        super().request_stop(reason)
        self.stop_reason = reason or "stop requested"

    @contextlib.contextmanager
    def stop_on_signal(self, signals=STOP_SIGNALS):
        """torchrl's ``Trainer.stop_on_signal``, with :class:`~torchrl_pql.signals.StopOnSignal`."""
        with StopOnSignal(signals, on_request=lambda name: self.request_stop(f"received {name}")) as stop:
            yield stop

    def step_and_score(self) -> dict:
        """The checkpoint's metadata: its step, and the step's evaluation score if it has one."""
        step = self.completed_steps
        score = self.evaluation.latest_score(step) if self.evaluation is not None else None
        return {"step": step, **({"eval_score": score} if score is not None else {})}

    def precompile(self, update: Update, log=print) -> None:
        """Compiles the update on one batch before training, leaving no trace (:meth:`Update.precompile`);
        if inductor cannot build (e.g. no C++ compiler), training goes on eagerly."""
        device = torch.device(self.device or "cpu")
        with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):  # the sampler draws on the device
            batch = self.replay_buffer.sample(self.batch_size).to(device)
        reason = update.precompile(batch)  # restores the step count UpdateStepper's setup set
        if reason is not None:
            log(f"warning: torch.compile failed ({reason}); training eagerly "
                "(trainer.compile=false, or --no-compile, skips compiling)")

    def save_trainer(self, force_save: bool = False) -> None:
        # torchrl calls this only when a checkpoint is due (at the interval, on a signal, at the end)
        if isinstance(self.optimization_stepper, UpdateStepper):
            self.optimization_stepper.check(self)
        if self.checkpoint_rotation is None:
            return super().save_trainer(force_save=force_save)
        step = self.completed_steps
        ensure_space(self.checkpoint_rotation, step=step)
        try:
            super().save_trainer(force_save=force_save)
        except (OSError, RuntimeError) as err:  # ENOSPC, EIO (torch.save raises RuntimeError from its writer)
            raise CheckpointWriteError(
                f"the step-{step} checkpoint could not be written to {self.checkpoint_rotation.directory} "
                f"({type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}); nothing of it was kept, "
                f"the last good checkpoint is {self.checkpoint_rotation.latest() or 'none'}") from err


class TargetUpdatedInStep(TargetNetUpdater):
    """Stands in for the trainer's target updater when the update itself steps it: its ``step`` does
    nothing, and its state (saved under the trainer's ``target_net_updater``) is the real one's."""

    def __init__(self, updater: TargetNetUpdater) -> None:  # no super().__init__: nothing to discover
        self.updater = updater

    def step(self) -> None:
        pass

    def state_dict(self):
        return self.updater.state_dict()

    def load_state_dict(self, state_dict) -> None:
        self.updater.load_state_dict(state_dict)


class UpdateStepper(OptimizationStepper):
    """The trainer's optimization step as one :func:`~torchrl_pql.update.make_update` call: loss, backward, optimizer
    step and target update, compiled whole when asked, with no host read.

    torchrl's ``DefaultOptimizationStepper`` reads the gradient norm on the host every step (``float(gn)``) and lets a
    NaN reach the parameters (``tests/test_hooks.py`` shows it). Here the device's record of a skipped non-finite step
    is read every ``check_every`` steps (the log rows), at the last step and before every checkpoint (:meth:`check`),
    raising :class:`NonFiniteError`.
    """

    def __init__(self, update, *, check_every: int, last_step: int) -> None:
        self.update, self.check_every, self.last_step = update, check_every, last_step

    def step(self, trainer, sub_batch):
        losses = self.update(sub_batch)
        step = trainer.completed_steps
        if step % self.check_every == 0 or step >= self.last_step:
            self.check(trainer)
        return losses

    def check(self, trainer) -> None:
        try:
            self.update.check()
        except NonFiniteError:
            trainer.request_stop("non-finite value")  # no final evaluation on the way out
            raise

    def register(self, trainer, name: str = "optimization_stepper") -> None:
        super().register(trainer, name)
        trainer.register_op("setup", lambda: self.update.start_at(trainer.completed_steps))


def make_logger(cfg: PQLConfig, run_dir: pathlib.Path):
    backend = cfg.logger.backend
    if backend == "none":
        return None
    from torchrl.record.loggers import get_logger

    # wandb: offline unless WANDB_MODE=online (runs without a network; sync later), as wandb.init's own mode through
    # torchrl's kwargs: torchrl's offline flag sets WANDB_MODE=dryrun, which recent wandb does not take for offline
    # without an API key.
    wandb = {"wandb_kwargs": {"project": "torchrl_pql", "mode": os.environ.get("WANDB_MODE", "offline")}} if backend == "wandb" else {}
    return get_logger(backend, logger_name=str(run_dir), experiment_name="logs" if backend == "csv" else run_dir.name, **wandb)


# ----------------------------------------------------------------------------- the trainer


def _run_dir(cfg: PQLConfig) -> pathlib.Path:
    if not cfg.trainer.run_dir:
        raise ValueError("config: trainer.run_dir is not set: name the run's directory "
                         "(torchrl-pql train picks one under <data dir>/runs)")
    return pathlib.Path(cfg.trainer.run_dir)


def make_trainer(cfg: PQLConfig, dataset: OfflineDataset, *, log=print) -> PQLTrainer:
    """A torchrl ``OfflineToOnlineTrainer`` around PQLLoss, with PQL's hooks, for ``cfg.trainer.steps`` offline steps,
    then ``cfg.trainer.online_steps`` online ones.

    No gradient clipping (FQL does not clip), Adam/AdamW as configured, the target update after the optimizer step. It
    is what torchrl's ``FQLTrainer`` builds (``enable_logging=False``), except that ``FQLTrainer`` 0.15 does not pass
    ``anneal_frames`` on, so it would always anneal balanced sampling to all-online (FQL keeps it at one half).
    """
    run_dir = _run_dir(cfg)
    loss = build_loss(cfg, dataset)
    optimizer = build_optimizer(cfg, loss)
    logger = make_logger(cfg, run_dir)
    rotation = rotation_of(cfg, run_dir)  # a bad keep_last is named before any environment is built
    online = cfg.trainer.online_steps
    if online:
        make_torchrl_env(dataset)[0].close()  # fail now, not after the offline phase, if there is no environment
    target_updater = SoftUpdate(loss, tau=cfg.trainer.tau)
    update = make_update(loss, optimizer, target_updater, compile=cfg.trainer.compile, mode=cfg.trainer.compile_mode,
                         cudagraphs=cfg.trainer.cudagraphs, scope=cfg.trainer.compile_scope)
    total = cfg.trainer.steps + online
    train_log = TrainLog(interval=cfg.logger.interval, total=total, progress=cfg.logger.progress, logger=logger)
    evaluation = None
    if cfg.eval.episodes:
        env, max_steps = make_torchrl_env(dataset)  # the episode step limit, read once (each evaluation builds its env)
        env.close()
        evaluation = StepEvaluatorHook(
            functools.partial(make_evaluator, dataset, loss.actor_network, episodes=cfg.eval.episodes,
                              seed=cfg.trainer.seed, max_steps=max_steps),
            every_steps=cfg.eval.interval, last_step=total, also_at=(cfg.trainer.steps,) if online else (),
            synchronous=cfg.eval.mode == "sync", dataset=dataset, history=train_log.history, log=log,
        )
    # The checkpoint's "replay_buffer" is the online transitions only (MixedReplayBuffer.state_dict).
    return PQLTrainer(
        update=update,
        train_log=train_log,
        evaluation=evaluation,
        video=VideoHook(dataset, run_dir / "videos", every_steps=cfg.eval.video_interval, episodes=cfg.eval.video_episodes,
                        size=cfg.eval.video_size, seed=cfg.trainer.seed, log=log) if cfg.eval.video_interval else None,
        precompile=cfg.trainer.compile,
        log=log,
        loss_module=loss,
        optimizer=optimizer,
        replay_buffer=make_replay_buffer(dataset, online_capacity=online, balanced=cfg.data.balanced_sampling,
                                         device=cfg.trainer.device),
        target_net_updater=target_updater,
        offline_steps=cfg.trainer.steps,
        collector=collector_factory(dataset, loss.actor_network, device=cfg.trainer.device) if online else None,
        total_frames=online,
        anneal_frames=cfg.data.anneal_steps,  # 0 keeps the balanced fraction; uniform sampling has none
        enable_logging=False,  # as FQLTrainer: TrainLog logs
        batch_size=cfg.data.batch_size,
        clip_grad_norm=False,
        clip_norm=None,
        progress_bar=False,  # torchrl's counts collected frames; TrainLog shows steps
        save_trainer_interval=cfg.trainer.checkpoint_interval,
        log_interval=cfg.logger.interval,
        logger=logger,
        checkpoint=VerifiedCheckpoint(),
        checkpoint_rotation=rotation,
        auto_log_optim_steps=False,  # it would keep every step's losses in memory; TrainLog logs
    )


def rotation_of(cfg: PQLConfig, run_dir: pathlib.Path) -> BestCheckpointRotation:
    """The run directory's checkpoint rotation: the newest ``trainer.keep_last`` and the best evaluated."""
    return BestCheckpointRotation(run_dir / CHECKPOINTS, keep_last=cfg.trainer.keep_last, keep_best=("eval_score", "max"))


def train(cfg: PQLConfig, dataset: OfflineDataset, *, resume: bool = False, log=print,
          stop_signals=STOP_SIGNALS) -> dict:
    """Trains ``cfg.trainer.steps`` offline gradient steps, then ``cfg.trainer.online_steps`` online ones (one
    environment step each), through torchrl's OfflineToOnlineTrainer; returns the run's metrics.

    With ``resume``, continues from the run directory's newest readable checkpoint. torch's thread count, denormal
    flushing and the torch, numpy and ``random`` global generators are left as the caller had them. Raises
    :class:`Interrupted` after a checkpoint on any of ``stop_signals`` (a sweep's job adds its scheduler's pre-emption
    signal), and :class:`NonFiniteError` (no checkpoint after the fault) on a NaN or inf.
    """
    validate(cfg)
    run_dir = _run_dir(cfg)
    with hold(run_dir):  # one process per run directory; nothing in it is written before the checks
        if resume:
            for change in check_resume(cfg, run_dir):
                log(f"resume: {change}")
        elif (existing := BestCheckpointRotation(run_dir / CHECKPOINTS, keep_last=1).latest()) is not None:
            raise RunExists(f"run directory {run_dir} holds a run ({existing.name}): continue it with --resume, "
                            "or train in another --run-dir")
        # the run seeds the global generators and flushes denormals; the caller's come back
        with run_state(cfg.trainer.device, threads=cfg.trainer.threads, flush_denormal=cfg.trainer.flush_denormal,
                       wandb=cfg.logger.backend == "wandb", log=log):
            return _train(cfg, dataset, run_dir, resume=resume, log=log, stop_signals=stop_signals)


def _train(cfg: PQLConfig, dataset: OfflineDataset, run_dir: pathlib.Path, *, resume: bool, log, stop_signals) -> dict:
    torch.manual_seed(cfg.trainer.seed)
    np.random.seed(cfg.trainer.seed)
    random.seed(cfg.trainer.seed)
    trainer = make_trainer(cfg, dataset, log=log)
    if resume:
        path = restore_latest(trainer.checkpoint, trainer.checkpoint_rotation, log=log)
        log(f"resumed {run_dir} at step {trainer.completed_steps} ({path.name})" if path
            else f"no checkpoint in {run_dir}; starting from step 0")
    (run_dir / "config.json").write_text(json.dumps(to_dict(cfg), indent=2))
    with trainer.stop_on_signal(stop_signals) as stop:
        trainer.train()
    history = trainer.train_log.history
    metrics = {"config": to_dict(cfg), "dataset": dataset.name, **history}
    if stop.requested:
        raise Interrupted(f"{stop.signal_name} at step {trainer.completed_steps}; checkpoint {trainer.checkpoint_rotation.latest()}",
                          signals=stop.received)
    (run_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


__all__ = ["CHECKPOINTS", "Interrupted", "NonFiniteError", "PQLTrainer", "UpdateStepper", "build_loss", "build_optimizer",
           "make_trainer", "restore_latest", "train"]
