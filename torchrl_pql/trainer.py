"""PQL through torchrl's ``FQLTrainer``: dataset -> replay buffer -> PQLLoss -> optimizer -> evaluation -> logs.

The loop, checkpoints (``torchrl.checkpoint``), RNG capture (``GlobalRNGState``,
CUDA included) and signal handling (``stop_on_signal``) are torchrl's. This module
builds the pieces from a :class:`~torchrl_pql.config.PQLConfig` and adds, as
hooks, what torchrl 0.15 does not do for an offline run:

- :class:`GuardedOptimizationStepper`: stops before the optimizer step on a NaN/inf
  loss term or gradient norm, naming it and the step;
- :class:`TrainLog`: rows every ``logger.interval`` steps (steps/s, gradient norm,
  losses) to the logger, the progress bar and ``metrics.json``;
- :class:`StepEvaluatorHook`: torchrl's ``EvaluatorHook`` counted in gradient
  steps (torchrl's counts collected frames, which stay 0 while training offline);
- :class:`BestCheckpointRotation`: ``keep_best`` over the checkpoints that carry
  an evaluation (torchrl's requires the metric on every checkpoint);
- :func:`restore_latest`: a corrupt or truncated newest checkpoint is named and
  the previous one is used (torchrl's rotation picks the newest and fails).
"""
from __future__ import annotations

import dataclasses
import json
import pathlib
import time
import warnings

import torch
from torchrl.checkpoint import Checkpoint, CheckpointRotation
from torchrl.objectives import SoftUpdate
from torchrl.trainers import EvaluatorHook, OptimizationStepper, TrainerHookBase
from torchrl.trainers.algorithms import FQLTrainer

from torchrl_pql.config import PQLConfig, loss_kwargs, make_pql_loss, to_dict, validate
from torchrl_pql.data.datasets import OfflineDataset
from torchrl_pql.evaluate import make_evaluator, scores
from torchrl_pql.loss import PQLLoss
from torchrl_pql.networks import make_pql_networks

CHECKPOINTS = "checkpoints"  # the rotation directory inside a run directory
NOT_SAVED = ("replay_buffer",)  # the offline dataset is data, not state: never copied into checkpoints


class NonFiniteError(RuntimeError):
    """A loss or gradient became NaN or infinite; the message names the term and step."""


class Interrupted(RuntimeError):
    """SIGINT or SIGTERM arrived; a checkpoint was written."""


def flush_denormals() -> float:
    """Turns on flushing denormal floats to zero (``torch.set_flush_denormal``) for the process.

    Denormals slow CPU kernels as they accumulate in long compiled runs
    (``benchmarks/speed.py --no-flush-denormal`` measures it). The setting is per
    thread and torch's worker threads copy it when they start, so it covers them
    only if set before torch's first parallel operation (``torchrl-pql`` sets it
    at start-up). Returns the share of a parallel operation's chunks that flush:
    1.0 when every thread does, 0.0 where the CPU cannot flush.
    """
    if not torch.set_flush_denormal(True):
        return 0.0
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
    return make_pql_loss(flow_policy=flow, actor_network=actor, qvalue_network=critics, **loss_kwargs(cfg.loss))


def build_optimizer(cfg: PQLConfig, loss: PQLLoss) -> torch.optim.Optimizer:
    """Adam or AdamW; the fused kernel on CPU and CUDA (same update rule, one pass over the parameters)."""
    cls = torch.optim.AdamW if cfg.optim.name == "adamw" else torch.optim.Adam
    fused = torch.device(cfg.trainer.device).type in ("cpu", "cuda")
    return cls(loss.parameters(), lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay, fused=fused or None)


def make_logger(cfg: PQLConfig, run_dir: pathlib.Path):
    if cfg.logger.backend == "none":
        return None
    import os

    from torchrl.record.loggers import get_logger

    if cfg.logger.backend == "wandb":
        # Offline unless the user asks for WANDB_MODE=online: runs without a network; sync later.
        offline = os.environ.setdefault("WANDB_MODE", "offline") == "offline"
        return get_logger("wandb", logger_name=str(run_dir), experiment_name=run_dir.name, project="torchrl_pql", offline=offline)
    if cfg.logger.backend == "tensorboard":
        return get_logger("tensorboard", logger_name=str(run_dir), experiment_name=run_dir.name)
    return get_logger("csv", logger_name=str(run_dir), experiment_name="logs")


# ----------------------------------------------------------------------------- hooks


class GuardedOptimizationStepper(OptimizationStepper):
    """One update as torchrl's ``DefaultOptimizationStepper`` does it (backward of the sum of
    the ``loss_*`` terms, optimizer step, zero_grad), with no clipping, that stops *before*
    the optimizer step when a loss term or the gradient norm is NaN or infinite, naming
    it and the step: no such value reaches the parameters or a checkpoint.

    The gradient norm is torch's fused ``get_total_norm`` (torchrl's default sums
    per-parameter squares in Python, about 5% of a step at ``[256, 256]``;
    ``benchmarks/trainer_overhead.py`` measures the trainer against a bare loop).
    """

    def _fail(self, trainer, message: str):
        trainer.request_stop("non-finite value")  # no final evaluation on the way out
        raise NonFiniteError(f"step {trainer.completed_steps}: {message} (not finite)")

    def step(self, trainer, sub_batch):
        losses = trainer.compute_loss(sub_batch)
        keys = [key for key in losses.keys() if key.startswith("loss")]
        total = sum(losses.get(key) for key in keys)
        if not torch.isfinite(total):
            key = next(k for k in keys if not torch.isfinite(losses.get(k)).all())
            self._fail(trainer, f"loss {key!r} is {losses.get(key).detach().flatten()[:4].tolist()}")
        total.backward()
        params = [p for group in trainer.optimizer.param_groups for p in group["params"] if p.grad is not None]
        norm = torch.nn.utils.get_total_norm([p.grad for p in params])
        if not torch.isfinite(norm):
            self._fail(trainer, f"'gradient norm' is {norm.flatten().tolist()}")
        trainer.optimizer.step()
        trainer.optimizer.zero_grad(set_to_none=True)
        losses.set("grad_norm", norm)
        return losses.detach()


class TrainLog(TrainerHookBase):
    """Every ``interval`` steps: a row of steps/s, gradient norm and the loss
    outputs' means, to the logger (``train/<key>``) and the run's history; the
    progress bar every step. The history is checkpointed with the run."""

    def __init__(self, trainer: FQLTrainer, *, interval: int, total: int, progress: bool, logger=None) -> None:
        self.trainer, self.interval, self.total, self.progress, self.logger = trainer, interval, total, progress, logger
        self.history: dict[str, list] = {"train": [], "eval": []}
        self.bar = None
        self._window = None

    def setup(self) -> None:
        from tqdm.auto import tqdm

        step = self.trainer.completed_steps
        self.bar = tqdm(total=self.total, initial=step, disable=not self.progress, unit="step", dynamic_ncols=True)
        self._window = (time.perf_counter(), step)

    def __call__(self, step: int, losses) -> None:
        self.bar.update()
        if step % self.interval and step != self.total:
            return
        start, first = self._window
        row = {"step": step, "steps_per_s": (step - first) / (time.perf_counter() - start)}
        row.update({key: value.float().mean().item() for key, value in losses.items()})
        self.history["train"].append(row)
        if self.logger is not None:
            for key, value in row.items():
                if key != "step":
                    self.logger.log_scalar(f"train/{key}", value, step=step)
        self.bar.set_postfix({"it/s": f"{row['steps_per_s']:.1f}", **{k[5:]: f"{row[k]:.3g}" for k in row if k.startswith("loss_")}})
        self._window = (time.perf_counter(), step)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()

    def state_dict(self):
        return {"history": json.dumps(self.history)}

    def load_state_dict(self, state_dict):
        self.history.clear()  # in place: the evaluation hook writes to the same history
        self.history.update(json.loads(state_dict["history"]))

    def register(self, trainer, name: str = "train_log") -> None:
        trainer.register_module(name, self)
        trainer.register_op("setup", self.setup)
        trainer.register_op("post_optim_complete_log", self)
        trainer.register_op("shutdown", self.close)


class StepEvaluatorHook(EvaluatorHook):
    """torchrl's ``EvaluatorHook``, scheduled by gradient steps instead of collected frames.

    torchrl's hook runs at ``post_steps`` and counts ``collected_frames``; an
    offline run has neither (``tests/test_trainer.py`` shows it never
    evaluates), so this one runs after each update (``post_optim``, after the
    target update). It evaluates every ``every_frames`` steps and at the last
    step, before that step's checkpoint is written. ``synchronous`` evaluations
    pause training; otherwise torchrl's Evaluator runs them in its thread and
    results are logged when they arrive. A run stopped by a signal or an error
    is not evaluated at its stop step.
    """

    def __init__(self, evaluator, *, every_steps: int, last_step: int, synchronous: bool, dataset, history, log=print):
        super().__init__(evaluator, every_frames=every_steps)
        self.last_step, self.synchronous, self.dataset, self.history, self.log = last_step, synchronous, dataset, history, log

    def _log_result(self, result) -> None:
        super()._log_result(result)
        step = int(result["eval/step"])
        row = {"step": step, **scores(result, self.dataset)}
        self.history["eval"].append(row)
        self.log(f"step {step}: " + ", ".join(f"{k} {v:.4g}" for k, v in row.items() if k != "step"))

    def _schedule(self) -> None:
        self._poll()
        step = self._trainer.completed_steps
        due = step >= self._next_due_frame or (step == self.last_step and self._last_triggered_frame != step)
        if not due or self.evaluator.pending:
            return
        if self.synchronous:
            self._last_triggered_frame = step
            self._log_result(self.evaluator.evaluate(self._policy_weights(), step=step))
        else:
            self._trigger(step)

    def _setup(self) -> None:
        pass  # nothing to evaluate before the first step

    def _shutdown(self) -> None:
        try:
            if not self._trainer._stop_training:
                self._drain()  # asynchronous results still on their way
                step = self._trainer.completed_steps
                if self._last_triggered_frame != step:  # the last step's evaluation was skipped while one ran
                    self._last_triggered_frame = step
                    self._log_result(self.evaluator.evaluate(self._policy_weights(), step=step))
        finally:
            self.evaluator.shutdown()

    def latest_score(self, step: int) -> float | None:
        """The score of the evaluation of step ``step``'s weights, if it has finished."""
        rows = [r for r in self.history["eval"] if r["step"] == step]
        if not rows:
            return None
        return next(rows[-1][k] for k in ("success", "normalized_score", "return") if k in rows[-1])

    def register(self, trainer, name: str = "evaluator_hook") -> None:
        self._trainer = trainer
        trainer.register_module(name, self)
        trainer.register_op("post_optim", self._schedule)
        trainer.register_op("shutdown", self._shutdown)


class BestCheckpointRotation(CheckpointRotation):
    """torchrl's rotation whose ``keep_best`` ignores checkpoints without the metric.

    torchrl's requires the metric in every checkpoint's metadata; a checkpoint
    written before an evaluation (or between evaluations) has none.
    """

    def _validate_metric(self, metadata) -> None:
        if self.keep_best is not None and self.keep_best[0] in metadata:
            super()._validate_metric(metadata)


def restore_latest(checkpoint: Checkpoint, rotation: CheckpointRotation, log=print) -> pathlib.Path | None:
    """Restores the newest readable checkpoint of ``rotation`` into ``checkpoint``'s
    components (the RNG state last); a corrupt or truncated one is named and skipped.
    Returns the checkpoint used, or None when there is none."""
    for path in reversed(rotation.checkpoints()):
        try:
            saved = set(Checkpoint.manifest(path)["components"])
            names = {n for n in checkpoint.components if n in saved and n != "rng"}
            checkpoint.load(path, components=names)
            if "rng" in saved and "rng" in checkpoint:
                checkpoint.load(path, components=["rng"])
            return path
        except Exception as err:  # a damaged payload raises many types (OSError, RuntimeError, ValueError, ...)
            reason = (str(err).splitlines() or [""])[0][:200]
            log(f"warning: checkpoint {path} is corrupt or truncated ({type(err).__name__}: {reason}); trying the previous one")
    return None


# ----------------------------------------------------------------------------- the trainer


def make_trainer(cfg: PQLConfig, dataset: OfflineDataset, *, log=print) -> FQLTrainer:
    """A torchrl ``FQLTrainer`` around PQLLoss, with PQL's hooks, for ``cfg.trainer.steps`` offline steps.

    No gradient clipping (FQL does not clip), Adam/AdamW as configured, the
    target update after the optimizer step.
    """
    run_dir = pathlib.Path(cfg.trainer.run_dir)
    loss = build_loss(cfg, dataset)
    if cfg.trainer.compile:
        loss.compile(mode=cfg.trainer.compile_mode)  # in place: checkpoint keys are unchanged
    optimizer = build_optimizer(cfg, loss)
    logger = make_logger(cfg, run_dir)
    rotation = BestCheckpointRotation(run_dir / CHECKPOINTS, keep_last=cfg.trainer.keep_last, keep_best=("eval_score", "max"))
    with warnings.catch_warnings():
        # torchrl 0.15 announces its default optimizer hook will become an OptimizationStepper
        # (which we use, see GuardedOptimizationStepper) and calls SAC-based trainers experimental.
        warnings.filterwarnings("ignore", "(The 'optimizer' hook stage|OptimizerHook will be replaced)", FutureWarning)
        warnings.filterwarnings("ignore", "SACTrainer is an experimental", UserWarning)
        trainer = _build_trainer(cfg, dataset, loss, optimizer, logger, rotation, log)
    return trainer


def _build_trainer(cfg, dataset, loss, optimizer, logger, rotation, log) -> FQLTrainer:
    trainer = FQLTrainer(
        loss_module=loss,
        optimizer=optimizer,
        replay_buffer=dataset.replay_buffer(cfg.data.batch_size, device=cfg.trainer.device),
        target_net_updater=SoftUpdate(loss, tau=cfg.trainer.tau),
        offline_steps=cfg.trainer.steps,
        batch_size=cfg.data.batch_size,
        clip_grad_norm=False,
        clip_norm=None,
        progress_bar=False,  # torchrl's counts collected frames; TrainLog shows steps
        save_trainer_interval=cfg.trainer.checkpoint_interval,
        log_interval=cfg.logger.interval,
        logger=logger,
        checkpoint=Checkpoint(),
        checkpoint_rotation=rotation,
        checkpoint_metadata=lambda t: _checkpoint_metadata(t, evaluation),
        auto_log_optim_steps=False,  # it would keep every step's losses in memory; TrainLog logs
    )
    # FQLTrainer takes no stepper argument in torchrl 0.15; the Trainer runs one when it is set
    # (its own default optimizer hook then stays registered but unused).
    trainer.optimization_stepper = GuardedOptimizationStepper()
    trainer.optimization_stepper.register(trainer)
    train_log = TrainLog(trainer, interval=cfg.logger.interval, total=cfg.trainer.steps, progress=cfg.logger.progress, logger=logger)
    train_log.register(trainer)
    evaluation = None
    if cfg.eval.episodes:
        evaluator = make_evaluator(dataset, loss.actor_network, episodes=cfg.eval.episodes, seed=cfg.trainer.seed)
        evaluation = StepEvaluatorHook(
            evaluator, every_steps=cfg.eval.interval, last_step=cfg.trainer.steps,
            synchronous=cfg.eval.mode == "sync", dataset=dataset, history=train_log.history, log=log,
        )
        evaluation.register(trainer)
    if cfg.trainer.compile:
        trainer.register_op("setup", lambda: _warm_up_compiled(trainer, log))
    checkpoint = trainer.checkpoint  # the trainer registers its components (RNG included) on it
    checkpoint.save_components = frozenset(set(checkpoint.components) - set(NOT_SAVED))
    trainer.train_log, trainer.evaluation, trainer.rotation = train_log, evaluation, rotation
    return trainer


def _checkpoint_metadata(trainer, evaluation) -> dict:
    step = trainer.completed_steps
    score = evaluation.latest_score(step) if evaluation is not None else None
    return {"step": step, **({"eval_score": score} if score is not None else {})}


def _warm_up_compiled(trainer: FQLTrainer, log) -> None:
    """Compiles the loss (forward and the backward inductor builds lazily) on one batch
    before training, outside the RNG stream and without an optimizer step; if inductor
    cannot build (e.g. no C++ compiler), training goes on eagerly."""
    loss = trainer.loss_module
    with torch.random.fork_rng(devices=[]):
        batch = trainer.replay_buffer.sample(trainer.batch_size).to(trainer.device or "cpu")
        try:
            out = loss(batch)
            sum(out[k] for k in loss.out_keys).backward()
        except torch._dynamo.exc.BackendCompilerFailed as err:
            cause = getattr(err, "inner_exception", None) or err
            reason = (str(cause).splitlines() or [""])[0][:200]
            log(f"warning: torch.compile failed ({type(cause).__name__}: {reason}); training eagerly "
                "(trainer.compile=false, or --no-compile, skips compiling)")
            loss._compiled_call_impl = None  # nn.Module.compile has no public undo
        finally:
            trainer.optimizer.zero_grad(set_to_none=True)


def train(cfg: PQLConfig, dataset: OfflineDataset, *, resume: bool = False, log=print) -> dict:
    """Trains ``cfg.trainer.steps`` gradient steps through torchrl's FQLTrainer; returns the run's metrics.

    With ``resume``, continues from the run directory's newest readable checkpoint.
    Raises :class:`Interrupted` after a checkpoint on SIGINT/SIGTERM, and
    :class:`NonFiniteError` (no checkpoint after the fault) on a NaN or inf.
    """
    validate(cfg)
    run_dir = pathlib.Path(cfg.trainer.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if cfg.trainer.threads:
        torch.set_num_threads(cfg.trainer.threads)
    if cfg.trainer.flush_denormal and (covered := flush_denormals()) < 1:
        log(f"note: denormals are flushed on {covered:.0%} of a parallel operation's work: torch's threads "
            "started before; call torchrl_pql.trainer.flush_denormals() before any torch work to cover them")
    import random

    import numpy as np

    torch.manual_seed(cfg.trainer.seed)
    np.random.seed(cfg.trainer.seed)
    random.seed(cfg.trainer.seed)
    trainer = make_trainer(cfg, dataset, log=log)
    if resume:
        path = restore_latest(trainer.checkpoint, trainer.rotation, log=log)
        log(f"resumed {run_dir} at step {trainer.completed_steps} ({path.name})" if path else f"no checkpoint in {run_dir}; starting from step 0")
    (run_dir / "config.json").write_text(json.dumps(to_dict(cfg), indent=2))
    with trainer.stop_on_signal() as stop:
        trainer.train()
    history = trainer.train_log.history
    metrics = {"config": to_dict(cfg), "dataset": dataset.name, **history}
    if stop.requested:
        raise Interrupted(f"{stop.signal_name} at step {trainer.completed_steps}; checkpoint {trainer.rotation.latest()}")
    (run_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


__all__ = ["make_trainer", "train", "NonFiniteError", "Interrupted", "restore_latest", "flush_denormals"]
