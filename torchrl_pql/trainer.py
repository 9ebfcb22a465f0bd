"""PQL through torchrl's ``OfflineToOnlineTrainer`` (``FQLTrainer``'s base): dataset -> replay
buffer -> PQLLoss -> optimizer -> evaluation -> logs, then optionally online fine-tuning
(collector -> replay buffer, ``torchrl_pql.online``).

The loop, checkpoints (``torchrl.checkpoint``), RNG capture (``GlobalRNGState``,
CUDA included), signal handling (``stop_on_signal``) and the online phase's collection
are torchrl's; this module builds the pieces from a :class:`~torchrl_pql.config.PQLConfig`
and adds PQL's stepper and hooks (``torchrl_pql.hooks``).
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import pathlib
import random
import sys
import warnings

import numpy as np
import torch
from hydra.utils import instantiate
from torchrl.checkpoint import Checkpoint
from torchrl.objectives import SoftUpdate
from torchrl.objectives.utils import TargetNetUpdater
from torchrl.trainers.algorithms import OfflineToOnlineTrainer

from torchrl_pql.checkpoints import (
    BestCheckpointRotation,
    CheckpointWriteError,
    VerifiedCheckpoint,
    ensure_space,
    restore_latest,
    verify,
)
from torchrl_pql.config import PQLConfig, apply, from_dict, to_dict, validate
from torchrl_pql.data import OfflineDataset, hub_name
from torchrl_pql.evaluate import EvalPolicy, evaluate, make_evaluator, make_torchrl_env, start_as_the_evaluator
from torchrl_pql.hooks import STOP_SIGNALS, Interrupted, StepEvaluatorHook, StopOnSignal, TrainLog, UpdateStepper, VideoHook
from torchrl_pql.loss import PQLLoss
from torchrl_pql.networks import make_pql_networks
from torchrl_pql.online import collector_factory, make_replay_buffer
from torchrl_pql.presets import task_preset
from torchrl_pql.rundir import RunExists, check_resume, hold
from torchrl_pql.update import NonFiniteError, Update, make_update

CHECKPOINTS = "checkpoints"  # the rotation directory inside a run directory


def flush_denormals() -> bool:
    """Turns on flushing denormal floats to zero (``torch.set_flush_denormal``) for this thread and
    the torch threads started after; returns whether the CPU can. :func:`train` does it for the run
    and restores the caller's setting after, ``torchrl-pql`` for the process.

    Denormals slow CPU kernels as they accumulate in long compiled runs
    (``benchmarks/speed.py --no-flush-denormal`` measures it). The setting is per
    thread and torch's worker threads copy it when they start, so it covers them
    only if set before torch's first parallel operation (``torchrl-pql`` sets it
    at start-up); :func:`denormal_flush_coverage` measures how much it covers.
    """
    return torch.set_flush_denormal(True)


def denormal_flush_coverage() -> float:
    """The share of a parallel operation's chunks that flush denormals now: 1.0 when every torch
    thread does, 0.0 where none does (or the CPU cannot)."""
    probe = torch.full((1 << 20,), 1e-39)  # large enough to be split across the threads
    return (probe * 1.0 == 0).float().mean().item()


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
    """torchrl's ``OfflineToOnlineTrainer`` whose optimization step is one
    :func:`~torchrl_pql.update.make_update` call (:class:`~torchrl_pql.hooks.UpdateStepper`),
    with PQL's log rows (``train_log``), step-scheduled evaluation (``evaluation``), the
    penalty's warm-up following the step, and the compiled update built before the first step.

    Every other argument is ``OfflineToOnlineTrainer``'s. Checkpoints carry the step and, when
    that step was evaluated, its score (``eval_score``, for ``BestCheckpointRotation``'s
    ``keep_best``). Five gaps of torchrl 0.15, each closed here in one place:

    - ``OfflineToOnlineTrainer`` takes no ``optimization_stepper`` argument (its base ``Trainer``
      does): the stepper is set after construction (upstream: pass it through);
    - ``SACTrainer`` runs ``target_net_updater.step()`` after every step, with no way for a stepper
      that updates the targets itself to say so: the trainer holds a :class:`TargetUpdatedInStep`
      (upstream: let a stepper declare that it updates the targets);
    - a checkpoint is written only after the stepper has read the device's record of non-finite
      steps (:meth:`save_trainer`; upstream: a ``pre_save`` hook stage);
    - ``request_stop`` keeps its reason private: :attr:`stop_reason` is it, ``None`` while
      training goes on (upstream: a public ``stop_reason``);
    - ``stop_on_signal`` takes any second signal as "interrupt now", even the copy of the first
      that a signal to a local sweep's process group brings: :meth:`stop_on_signal` uses
      :class:`~torchrl_pql.hooks.StopOnSignal`, which takes a signal within a second of the
      first as a copy (upstream: a window in ``StopOnSignal``).
    """

    def __init__(self, *, update: Update, train_log: TrainLog, evaluation: StepEvaluatorHook | None = None,
                 video: VideoHook | None = None, compile_warm_up: bool = False, log=print, **kwargs) -> None:
        target = kwargs.pop("target_net_updater")
        if kwargs.get("checkpoint_rotation") is not None:  # torchrl takes metadata only with a rotation
            kwargs.setdefault("checkpoint_metadata", PQLTrainer.step_and_score)
        super().__init__(target_net_updater=TargetUpdatedInStep(target), **kwargs)
        self.stop_reason: str | None = None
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
        if compile_warm_up:
            self.register_op("setup", lambda: self.warm_up(update, log))

    def request_stop(self, reason: str | None = None) -> None:
        super().request_stop(reason)
        self.stop_reason = reason or "stop requested"

    @contextlib.contextmanager
    def stop_on_signal(self, signals=STOP_SIGNALS):
        """torchrl's ``Trainer.stop_on_signal``, with :class:`~torchrl_pql.hooks.StopOnSignal`."""
        with StopOnSignal(signals, on_request=lambda name: self.request_stop(f"received {name}")) as stop:
            yield stop

    def step_and_score(self) -> dict:
        """The checkpoint's metadata: its step, and the step's evaluation score if it has one."""
        step = self.completed_steps
        score = self.evaluation.latest_score(step) if self.evaluation is not None else None
        return {"step": step, **({"eval_score": score} if score is not None else {})}

    def warm_up(self, update: Update, log=print) -> None:
        """Compiles the update on one batch before training, leaving no trace (:meth:`Update.warm_up`);
        if inductor cannot build (e.g. no C++ compiler), training goes on eagerly."""
        device = torch.device(self.device or "cpu")
        with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):  # the sampler draws on the device
            batch = self.replay_buffer.sample(self.batch_size).to(device)
        reason = update.warm_up(batch)  # restores the step count UpdateStepper's setup set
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


def make_logger(cfg: PQLConfig, run_dir: pathlib.Path):
    backend = cfg.logger.backend
    if backend == "none":
        return None
    from torchrl.record.loggers import get_logger

    # wandb: offline unless the user asks for WANDB_MODE=online (runs without a network; sync later), as
    # wandb.init's own mode through torchrl's kwargs: torchrl's offline flag sets WANDB_MODE=dryrun in the
    # process environment, which recent wandb does not take for offline without an API key.
    wandb = {"wandb_kwargs": {"project": "torchrl_pql", "mode": os.environ.get("WANDB_MODE", "offline")}} if backend == "wandb" else {}
    return get_logger(backend, logger_name=str(run_dir), experiment_name="logs" if backend == "csv" else run_dir.name, **wandb)


# ----------------------------------------------------------------------------- the trainer


def _run_dir(cfg: PQLConfig) -> pathlib.Path:
    if not cfg.trainer.run_dir:
        raise ValueError("config: trainer.run_dir is not set: name the run's directory "
                         "(torchrl-pql train picks one under <data dir>/runs)")
    return pathlib.Path(cfg.trainer.run_dir)


def make_trainer(cfg: PQLConfig, dataset: OfflineDataset, *, log=print) -> PQLTrainer:
    """A torchrl ``OfflineToOnlineTrainer`` around PQLLoss, with PQL's hooks, for
    ``cfg.trainer.steps`` offline steps, then ``cfg.trainer.online_steps`` online ones.

    No gradient clipping (FQL does not clip), Adam/AdamW as configured, the
    target update after the optimizer step. It is what torchrl's ``FQLTrainer`` builds
    (``enable_logging=False``), except that ``FQLTrainer`` 0.15 does not pass
    ``anneal_frames`` on, so it would always anneal balanced sampling to all-online
    (FQL keeps it at one half).
    """
    run_dir = _run_dir(cfg)
    loss = build_loss(cfg, dataset)
    optimizer = build_optimizer(cfg, loss)
    logger = make_logger(cfg, run_dir)
    rotation = _rotation(cfg, run_dir)  # a bad keep_last is named before any environment is built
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
        evaluator = make_evaluator(dataset, loss.actor_network, episodes=cfg.eval.episodes, seed=cfg.trainer.seed)
        evaluation = StepEvaluatorHook(
            evaluator, every_steps=cfg.eval.interval, last_step=total, also_at=(cfg.trainer.steps,) if online else (),
            synchronous=cfg.eval.mode == "sync", dataset=dataset, history=train_log.history, log=log,
        )
    # The checkpoint's "replay_buffer" is the online transitions only (MixedReplayBuffer.state_dict).
    with warnings.catch_warnings():
        # torchrl 0.15 announces its default optimizer hook will become an OptimizationStepper
        # (which we use: UpdateStepper) and calls SAC-based trainers experimental.
        warnings.filterwarnings("ignore", "(The 'optimizer' hook stage|OptimizerHook will be replaced)", FutureWarning)
        warnings.filterwarnings("ignore", "SACTrainer is an experimental", UserWarning)
        return PQLTrainer(
            update=update,
            train_log=train_log,
            evaluation=evaluation,
            video=VideoHook(dataset, run_dir / "videos", every_steps=cfg.eval.video_interval, episodes=cfg.eval.video_episodes,
                            size=cfg.eval.video_size, seed=cfg.trainer.seed, log=log) if cfg.eval.video_interval else None,
            compile_warm_up=cfg.trainer.compile,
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


def _rotation(cfg: PQLConfig, run_dir: pathlib.Path) -> BestCheckpointRotation:
    return BestCheckpointRotation(run_dir / CHECKPOINTS, keep_last=cfg.trainer.keep_last, keep_best=("eval_score", "max"))


def train(cfg: PQLConfig, dataset: OfflineDataset, *, resume: bool = False, log=print,
          stop_signals=STOP_SIGNALS) -> dict:
    """Trains ``cfg.trainer.steps`` offline gradient steps, then ``cfg.trainer.online_steps`` online
    ones (one environment step each), through torchrl's OfflineToOnlineTrainer; returns the run's metrics.

    With ``resume``, continues from the run directory's newest readable checkpoint.
    torch's thread count, denormal flushing and the torch, numpy and ``random`` global
    generators are left as the caller had them. Raises :class:`Interrupted` after a checkpoint on any of
    ``stop_signals`` (a sweep's job adds its scheduler's pre-emption signal), and :class:`NonFiniteError`
    (no checkpoint after the fault) on a NaN or inf.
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
        device = torch.device(cfg.trainer.device)
        cuda = [device.index if device.index is not None else torch.cuda.current_device()] if device.type == "cuda" else []
        threads = torch.get_num_threads()
        if cfg.trainer.threads:
            torch.set_num_threads(cfg.trainer.threads)
        numpy_state, python_state = np.random.get_state(), random.getstate()
        wandb_service = os.environ.get("WANDB_SERVICE")  # wandb's service, if the caller had one running
        try:
            # the run seeds the global generators and flushes denormals; the caller's come back
            with torch.random.fork_rng(devices=cuda), flushed_denormals(cfg.trainer.flush_denormal):
                if cfg.trainer.flush_denormal and (covered := denormal_flush_coverage()) < 1:
                    log(f"note: denormals are flushed on {covered:.0%} of a parallel operation's work: torch's threads "
                        "started before; call torchrl_pql.trainer.flush_denormals() before any torch work to cover them")
                return _train(cfg, dataset, run_dir, resume=resume, log=log, stop_signals=stop_signals)
        finally:  # as the caller had them
            torch.set_num_threads(threads)
            np.random.set_state(numpy_state)
            random.setstate(python_state)
            if cfg.logger.backend == "wandb" and wandb_service is None and "wandb" in sys.modules:
                sys.modules["wandb"].teardown()  # finishes the run and stops the service it started


def denormals_flushed() -> bool:
    """Whether this thread flushes denormal floats to zero now (torch has no getter: a probe)."""
    return bool((torch.tensor([1e-39]) * 1.0 == 0).item())


@contextlib.contextmanager
def flushed_denormals(enabled: bool = True):
    """The block with denormals flushed (:func:`flush_denormals`, if ``enabled``); this thread's
    setting as it was after."""
    before = denormals_flushed()
    if enabled:
        flush_denormals()
    try:
        yield
    finally:
        torch.set_flush_denormal(before)


def _train(cfg: PQLConfig, dataset: OfflineDataset, run_dir: pathlib.Path, *, resume: bool, log, stop_signals) -> dict:
    torch.manual_seed(cfg.trainer.seed)
    np.random.seed(cfg.trainer.seed)
    random.seed(cfg.trainer.seed)
    trainer = make_trainer(cfg, dataset, log=log)
    if resume:
        path = restore_latest(trainer.checkpoint, trainer.checkpoint_rotation, log=log)
        log(f"resumed {run_dir} at step {trainer.completed_steps} ({path.name})" if path else f"no checkpoint in {run_dir}; starting from step 0")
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




# ----------------------------------------------------------------------------- runs by name


def configure(dataset: str, overrides=(), values: dict | None = None, *, preset: bool = True) -> PQLConfig:
    """A run's configuration as ``torchrl-pql train`` builds it, in one merge, validated.

    In order: the config's defaults, the dataset's per-task preset
    (``torchrl_pql.presets``, unless ``preset=False``), ``values`` (dotted keys) and
    ``overrides`` (``"key=value"`` strings), so what the caller names wins.
    """
    if ":" not in dataset and pathlib.Path(dataset).expanduser().is_file():  # kept absolute: config.json reads from anywhere
        dataset = str(pathlib.Path(dataset).expanduser().resolve())
    return apply(PQLConfig(), task_preset(hub_name(dataset)) if preset else {}, dict(values or {}), list(overrides),
                 {"data.dataset": dataset})


def load_data(cfg: PQLConfig, data_dir=None) -> OfflineDataset:
    """``cfg``'s dataset, from ``data_dir`` or else ``cfg.data.data_dir`` or else the default cache; where
    ``cfg.data.data_dir`` is set, it becomes that directory's absolute path."""
    from torchrl_pql.data import default_data_dir, load_dataset  # here: tests patch torchrl_pql.data.load_dataset

    resolved = pathlib.Path(data_dir or cfg.data.data_dir or default_data_dir()).expanduser()
    if cfg.data.data_dir:
        cfg.data.data_dir = str(resolved.resolve())
    return load_dataset(cfg.data.dataset, data_dir=resolved, task=cfg.data.task)


def configure_and_load(dataset: str, overrides=(), values: dict | None = None, *, preset: bool = True,
                       data_dir=None) -> tuple[PQLConfig, OfflineDataset]:
    """:func:`configure`, then :func:`load_data`: the configuration is checked before the dataset is loaded."""
    cfg = configure(dataset, overrides, values, preset=preset)
    return cfg, load_data(cfg, data_dir)


def load_run(run_dir, *, best: bool = False, data_dir=None) -> tuple[PQLConfig, OfflineDataset, PQLLoss, pathlib.Path]:
    """A run directory's config, dataset and loss with its newest readable (or best-evaluated)
    checkpoint loaded, and that checkpoint's path."""
    run_dir = pathlib.Path(run_dir)
    if not (run_dir / "config.json").is_file():
        raise FileNotFoundError(f"{run_dir} is not a run directory (no config.json)")
    cfg = from_dict(json.loads((run_dir / "config.json").read_text()))
    dataset = load_data(cfg, data_dir)
    loss = build_loss(cfg, dataset)
    rotation = _rotation(cfg, run_dir)
    checkpoint = VerifiedCheckpoint(loss_module=loss)
    if best:
        path = rotation.best()
        if path is None:
            raise FileNotFoundError(f"{run_dir} has no evaluated checkpoint (best needs one)")
        verify(path)
        checkpoint.load(path, components=["loss_module"])
    else:
        path = restore_latest(checkpoint, rotation, log=lambda m: print(m, file=sys.stderr))
    if path is None:
        raise FileNotFoundError(f"{run_dir} has no readable checkpoint")
    return cfg, dataset, loss, path


def load_policy(run_dir, *, best: bool = False, seed: int = 0, data_dir=None, return_env: bool = False):
    """A run's trained one-step policy, as its evaluation runs it: a ``TensorDictModule``
    (:class:`~torchrl_pql.evaluate.EvalPolicy`) reading ``"observation"`` and writing ``"action"``
    in [-1, 1], with fresh N(0, I) noise per step from its own generator seeded ``seed`` (so a
    rollout is reproducible and leaves torch's global generator alone).

    With ``return_env=True`` it returns ``(policy, env)``: the dataset's environment as a torchrl
    env seeded ``seed``, whose torchrl ``ActionScaling`` maps the policy's actions to the
    environment's own bounds (``env.rollout(1000, policy)`` runs one episode, the first one
    ``torchrl-pql eval --seed`` plays; the environment ends it at its step limit). ``best`` takes
    the best-evaluated checkpoint instead of the newest.

        >>> policy, env = torchrl_pql.load_policy("runs/a", return_env=True)  # doctest: +SKIP
        >>> episode = env.rollout(1000, policy)                                # doctest: +SKIP
        >>> episode["next", "success"][-1]                                      # doctest: +SKIP
    """
    _, dataset, loss, _ = load_run(run_dir, best=best, data_dir=data_dir)
    policy = EvalPolicy(loss.actor_network, seed=seed).eval()
    if not return_env:
        return policy
    env = make_torchrl_env(dataset, seed=seed)[0]
    start_as_the_evaluator(env, policy)
    return policy, env


def evaluate_run(run_dir, *, episodes: int = 50, seed: int = 12345, best: bool = False, data_dir=None, progress: bool = False,
                 video_dir=None, video_episodes: int = 4, video_size: int = 160) -> dict:
    """Evaluates a run directory's newest readable (or best-evaluated) checkpoint on the
    dataset's environment (no scores with ``episodes=0``); returns the checkpoint's name and step
    with the scores. With ``video_dir``, ``video_episodes`` more episodes are rendered into it
    (:func:`torchrl_pql.video.record`), listed under ``"videos"``."""
    if video_dir is not None:
        from torchrl_pql.video import check_video, record

        check_video(video_episodes, video_size)  # before the run is loaded and evaluated
    _, dataset, loss, path = load_run(run_dir, best=best, data_dir=data_dir)
    result = {"checkpoint": path.name, "step": Checkpoint.manifest(path)["metadata"]["step"]}
    if episodes:
        result.update(evaluate(loss.actor_network, dataset, episodes=episodes, seed=seed, progress=progress))
    if video_dir is not None:
        videos, _ = record(loss.actor_network, dataset, video_dir, episodes=video_episodes, seed=seed, size=video_size,
                        log=lambda m: print(m, file=sys.stderr))
        result["videos"] = [str(p) for p in videos]
    return result


__all__ = ["make_trainer", "train", "configure", "load_data", "configure_and_load", "load_run", "load_policy", "evaluate_run", "NonFiniteError", "Interrupted", "restore_latest", "flush_denormals", "denormal_flush_coverage"]
