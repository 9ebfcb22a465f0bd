"""The trainer hooks torchrl 0.15 lacks for an offline PQL run: :class:`TrainLog`, :class:`StepEvaluatorHook` and
:class:`VideoHook`, each with a test of what torchrl does alone (``tests/test_hooks.py``). Signals are
``torchrl_pql.signals``, the optimization step ``torchrl_pql.trainer.UpdateStepper``, checkpoints
``torchrl_pql.checkpoints``."""
from __future__ import annotations

import importlib.util
import json
import pathlib
import time

import torch
from torchrl.trainers import TrainerHookBase

from torchrl_pql.evaluate import scores
from torchrl_pql.report import score_key


class TrainLog(TrainerHookBase):
    """Every ``interval`` steps, a row of steps/s, gradient norm, the loss outputs' means and (online) environment steps
    collected, to the logger (``train/<key>``) and the run's history (checkpointed); the progress bar every step."""

    def __init__(self, *, interval: int, total: int, progress: bool, logger=None) -> None:
        self.interval, self.total, self.progress, self.logger = interval, total, progress, logger
        self.history: dict[str, list] = {"train": [], "eval": []}
        self.trainer = self.bar = self._window = None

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
        if self.trainer.collected_frames:
            row["online_frames"] = self.trainer.collected_frames  # environment steps of the online phase so far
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
        self.trainer = trainer
        trainer.register_module(name, self)
        trainer.register_op("setup", self.setup)
        trainer.register_op("post_optim_complete_log", self)
        trainer.register_op("shutdown", self.close)


class StepEvaluatorHook(TrainerHookBase):
    """Evaluation through torchrl's :class:`~torchrl.collectors.Evaluator`, scheduled by gradient steps.

    torchrl's ``EvaluatorHook`` runs at ``post_steps`` and counts ``collected_frames``; an offline run has neither
    (``tests/test_hooks.py`` shows it never evaluates), and its scheduling is private, so this hook uses the Evaluator's
    public API (upstream: an ``EvaluatorHook`` that counts optimizer steps). At ``post_optim`` (after the target update)
    it evaluates every ``every_steps`` steps, at the last step and at ``also_at`` (the offline phase's end), before that
    step's checkpoint. ``synchronous`` evaluations pause training; others run in the Evaluator's thread and are logged
    on arrival (so checkpoints carry no score for ``keep_best``). A run stopped by a signal or error is not evaluated at
    its stop step. Results go to the trainer's logger (``evaluation/<metric>``, torchrl's names) and ``history["eval"]``.

    Each evaluation runs on an Evaluator of its own, ``evaluator_factory()``, shut down once its result is logged: its
    environment and noise start from their seed, so every evaluation of a run plays the same initial states and noise,
    and a step's score depends on its weights alone, as a resumed run needs (one Evaluator carries its environment's RNG
    from one evaluation to the next, and a resume would start it again; torchrl's ``Evaluator.state_dict`` holds its
    step counter only)."""

    def __init__(self, evaluator_factory, *, every_steps: int, last_step: int, synchronous: bool, dataset, history,
                 log=print, also_at: tuple[int, ...] = (), wait_at_end_timeout: float = 60.0):
        if not callable(evaluator_factory):
            raise TypeError(f"StepEvaluatorHook takes a function that makes an Evaluator (one per evaluation), "
                            f"got {type(evaluator_factory).__name__}")
        self.evaluator_factory, self.evaluator = evaluator_factory, None  # the evaluation in flight's
        self.every_steps, self.milestones = every_steps, {last_step, *also_at}
        self.synchronous, self.dataset, self.history, self.log = synchronous, dataset, history, log
        self.wait_at_end_timeout = wait_at_end_timeout
        self.next_due, self.last_triggered, self.last_completed = every_steps, None, None
        self.trainer = None

    def weights(self):
        from torchrl.collectors import Evaluator

        return Evaluator.extract_weights(self.trainer.loss_module.actor_network)

    def log_result(self, result) -> None:
        step = int(result["eval/step"])
        self.last_completed = step
        self.next_due = max(self.next_due, (step // self.every_steps + 1) * self.every_steps)
        if self.trainer.logger is not None:
            self.trainer.logger.log_metrics({f"evaluation/{k.partition('/')[2] or k}": v for k, v in result.items()}, step=step)
        row = {"step": step, **scores(result, self.dataset)}
        self.history["eval"].append(row)
        self.log(f"step {step}: " + ", ".join(f"{k} {v:.4g}" for k, v in row.items() if k != "step"))

    def start_evaluator(self):
        self.close_evaluator()
        self.evaluator = self.evaluator_factory()
        return self.evaluator

    def close_evaluator(self) -> None:
        evaluator, self.evaluator = self.evaluator, None
        if evaluator is not None:
            evaluator.shutdown()

    def log_and_close(self, result) -> None:
        self.close_evaluator()  # its one evaluation is done
        self.log_result(result)

    def poll(self) -> None:
        if self.evaluator is not None and (result := self.evaluator.poll()) is not None:
            self.log_and_close(result)

    @property
    def awaiting(self) -> bool:
        """A triggered evaluation whose result has not been logged. torchrl's Evaluator clears ``pending`` up to 0.1 s
        before its result can be polled: ``pending`` alone would start another one then, and miss the last result."""
        return self.last_triggered is not None and self.last_triggered != self.last_completed

    def evaluate_now(self, step: int) -> None:
        self.last_triggered = step
        try:
            result = self.start_evaluator().evaluate(self.weights(), step=step)
        finally:
            self.close_evaluator()
        self.log_result(result)

    def schedule(self) -> None:
        self.poll()
        step = self.trainer.completed_steps
        due = step >= self.next_due or (step in self.milestones and self.last_triggered != step)
        if not due or self.awaiting or (self.evaluator is not None and self.evaluator.pending):
            return
        if self.synchronous:
            self.evaluate_now(step)
        elif self.start_evaluator().trigger_eval(self.weights(), step=step):
            self.last_triggered = step

    def setup(self) -> None:
        # Nothing to evaluate before the first step; the next one follows the configured interval from the step reached
        # (torchrl's hook restores the checkpoint's next due step: a resume with another eval.interval keeps the old one).
        self.next_due = (self.trainer.completed_steps // self.every_steps + 1) * self.every_steps

    def shutdown(self) -> None:
        stopped = getattr(self.trainer, "stop_reason", None) is not None  # PQLTrainer's (torchrl keeps its own private)
        try:
            if not stopped:
                self.poll()
                while self.awaiting:  # an evaluation still running: its result, however long it takes
                    result = self.evaluator.wait(timeout=self.wait_at_end_timeout)
                    if result is not None:
                        self.log_and_close(result)
                    elif not self.evaluator.pending:
                        break  # nothing runs any more, and no result came
                    else:
                        self.log(f"waiting for the evaluation of step {self.last_triggered}")
                if self.last_triggered != self.trainer.completed_steps:  # skipped while another one ran
                    self.evaluate_now(self.trainer.completed_steps)
        finally:
            self.close_evaluator()

    def state_dict(self):
        return {"next_due_step": self.next_due, "last_completed_step": self.last_completed}

    def load_state_dict(self, state_dict) -> None:
        # Nothing is in flight after a restore, so the step last triggered is the step last evaluated (left at None, a
        # run resumed at its last step would evaluate it again). "*_frame": the keys of 0.1.0's checkpoints.
        self.next_due = int(state_dict.get("next_due_step", state_dict.get("next_due_frame")))
        last = state_dict.get("last_completed_step", state_dict.get("last_completed_frame"))
        self.last_completed = self.last_triggered = None if last is None else int(last)

    def latest_score(self, step: int) -> float | None:
        """The score of the evaluation of step ``step``'s weights, if it has finished."""
        row = next((r for r in reversed(self.history["eval"]) if r["step"] == step), None)
        return None if row is None else row[score_key(row, "return")]

    def register(self, trainer, name: str = "evaluator_hook") -> None:
        self.trainer = trainer
        trainer.register_module(name, self)
        trainer.register_op("setup", self.setup)
        trainer.register_op("post_optim", self.schedule)
        trainer.register_op("shutdown", self.shutdown)


class VideoHook(TrainerHookBase):
    """Every ``every_steps`` gradient steps, ``episodes`` episodes of the policy with that step's weights, rendered
    (:func:`torchrl_pql.video.render_episodes`, training paused) into ``directory`` as ``step-<n>_episode-<i>_...``
    files, and to a wandb or tensorboard logger as ``evaluation/video`` if its encoder (moviepy) is installed (said once
    if not); torch's global generator is left as it was. Written here: torchrl's ``LogValidationReward`` counts collected
    frames, as ``EvaluatorHook`` does (the writer: see ``torchrl_pql.video``)."""

    def __init__(self, dataset, directory, *, every_steps: int, episodes: int = 1, size: int = 160, seed: int = 0, log=print):
        self.dataset, self.directory, self.every_steps, self.episodes = dataset, pathlib.Path(directory), every_steps, episodes
        self.size, self.seed, self.log, self.trainer, self.said = size, seed, log, None, False

    def __call__(self) -> None:
        from torchrl_pql.video import record

        step = self.trainer.completed_steps
        if step % self.every_steps or self.trainer.stop_reason is not None:
            return
        with torch.random.fork_rng(devices=[]):
            paths, frames = record(self.trainer.loss_module.actor_network, self.dataset, self.directory,
                                   episodes=self.episodes, size=self.size, seed=self.seed, prefix=f"step-{step}_", log=self.log)
        self.log(f"step {step}: video {', '.join(p.name for p in paths)}")
        logger = self.trainer.logger
        # tensorboard's video needs moviepy < 2 (torch imports moviepy.editor), wandb's any moviepy
        encoder = {"WandbLogger": "moviepy", "TensorboardLogger": "moviepy.editor"}.get(type(logger).__name__)
        if encoder is None:
            return
        try:
            missing = importlib.util.find_spec(encoder) is None
        except ModuleNotFoundError:  # moviepy.editor's parent is missing
            missing = True
        if missing:
            if not self.said:
                self.log(f"video: the {type(logger).__name__} needs {encoder} for videos; they are in {self.directory}")
                self.said = True
            return
        for video in frames:  # (1, T, C, H, W), as torchrl's loggers take it
            logger.log_video("evaluation/video", video.permute(0, 3, 1, 2).unsqueeze(0), step=step)

    def register(self, trainer, name: str = "video_hook") -> None:
        self.trainer = trainer
        trainer.register_op("post_optim", self)


__all__ = ["StepEvaluatorHook", "TrainLog", "VideoHook"]
