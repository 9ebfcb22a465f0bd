"""Runs by name: a run's configuration and data as ``torchrl-pql train`` makes them, and a finished
run directory's policy, evaluation and checkpoint (``torchrl-pql eval``, :func:`torchrl_pql.load_policy`)."""
from __future__ import annotations

import pathlib
import sys

from torchrl.checkpoint import Checkpoint

from torchrl_pql.checkpoints import VerifiedCheckpoint, restore_latest, verify
from torchrl_pql.config import PQLConfig, apply, read_config
from torchrl_pql.data import OfflineDataset, hub_name
from torchrl_pql.evaluate import EvalPolicy, evaluate, make_torchrl_env, start_as_the_evaluator
from torchrl_pql.loss import PQLLoss
from torchrl_pql.options import EVAL_EPISODES, EVAL_SEED
from torchrl_pql.presets import task_preset
from torchrl_pql.trainer import build_loss, rotation_of


def configure(dataset: str, overrides=(), values: dict | None = None, *, preset: bool = True) -> PQLConfig:
    """A run's configuration as ``torchrl-pql train`` builds it, in one merge, validated. In order: the config's
    defaults, the dataset's per-task preset (``torchrl_pql.presets``, unless ``preset=False``), ``values`` (dotted keys)
    and ``overrides`` (``"key=value"`` strings), so what the caller names wins."""
    if ":" not in dataset and pathlib.Path(dataset).expanduser().is_file():  # kept absolute: config.json reads from anywhere
        dataset = str(pathlib.Path(dataset).expanduser().resolve())
    cfg = apply(PQLConfig(), task_preset(hub_name(dataset)) if preset else {}, dict(values or {}), list(overrides),
                {"data.dataset": dataset})
    if cfg.data.data_dir:  # absolute, for the same reason
        cfg.data.data_dir = str(pathlib.Path(cfg.data.data_dir).expanduser().resolve())
    return cfg


def load_data(cfg: PQLConfig, data_dir=None) -> OfflineDataset:
    """``cfg``'s dataset, from ``data_dir`` or else ``cfg.data.data_dir`` or else the default cache."""
    from torchrl_pql.data import default_data_dir, load_dataset  # here: tests patch torchrl_pql.data.load_dataset

    resolved = pathlib.Path(data_dir or cfg.data.data_dir or default_data_dir()).expanduser()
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
    cfg = read_config(run_dir / "config.json")
    dataset = load_data(cfg, data_dir)
    loss = build_loss(cfg, dataset)
    rotation = rotation_of(cfg, run_dir)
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
    (:class:`~torchrl_pql.evaluate.EvalPolicy`) reading ``"observation"`` and writing ``"action"`` in [-1, 1], with
    fresh N(0, I) noise per step from its own generator seeded ``seed`` (so a rollout is reproducible and leaves torch's
    global generator alone).

    With ``return_env=True`` it returns ``(policy, env)``: the dataset's environment as a torchrl env seeded ``seed``,
    whose torchrl ``ActionScaling`` maps the policy's actions to the environment's own bounds
    (``env.rollout(1000, policy)`` runs one episode, the first one ``torchrl-pql eval --seed`` plays; the environment
    ends it at its step limit). ``best`` takes the best-evaluated checkpoint instead of the newest.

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


def evaluate_run(run_dir, *, episodes: int = EVAL_EPISODES, seed: int = EVAL_SEED, best: bool = False, data_dir=None,
                 progress: bool = False, video_dir=None, video_episodes: int = 4, video_size: int = 160) -> dict:
    """Evaluates a run directory's newest readable (or best-evaluated) checkpoint on the dataset's environment (no
    scores with ``episodes=0``); returns the checkpoint's name and step with the scores. With ``video_dir``,
    ``video_episodes`` more episodes are rendered into it (:func:`torchrl_pql.video.record`), listed under
    ``"videos"``."""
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

__all__ = ["configure", "configure_and_load", "evaluate_run", "load_data", "load_policy", "load_run"]
