"""The one configuration of a PQL run, for Hydra and the trainer: nested dataclasses named like the constructors'
arguments.

Each hyperparameter is declared once, in :mod:`torchrl_pql.options` (torch-free, so the CLI's ``--help`` needs no
torch), with its default and help; this module makes the sections Hydra's (``ConfigStore``: ``loss=pql`` and the whole
run as ``pql``), merges overrides and checks values.

- ``loss``: :class:`PQLLossConfig`, torchrl's ``FQLLossConfig`` plus the variant, ``time_sampler``
  (:class:`~torchrl_pql.BetaTimeSampler`) and ``jacobian_regularizer`` (:class:`~torchrl_pql.JacobianRegularizer`);
- ``networks``: :func:`~torchrl_pql.make_pql_networks`;
- ``optim``, ``data``, ``eval``, ``logger``, ``trainer``: the optimizer, the dataset and replay sampling, evaluation,
  logging and the training run.

Overrides are OmegaConf dot-lists (``loss.jacobian_regularizer.weight=0.01``), as in a Hydra application; presets
(``torchrl_pql.presets``) are such overrides, as data.
"""
from __future__ import annotations

import dataclasses
import json
import operator
import pathlib
from dataclasses import dataclass, field
from typing import Any

from torchrl_pql.extras import require

require("train", "torchrl_pql.config")

from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf
from torchrl.trainers.algorithms.configs.objectives import FQLLossConfig

from torchrl_pql.loss import PQLLoss
from torchrl_pql.options import (  # noqa: F401  (the sections, as this module's names)
    DataConfig,
    EvalConfig,
    JacobianRegularizerConfig,
    LoggerConfig,
    LossOptions,
    NetworksConfig,
    OptimConfig,
    RunOptions,
    TimeSamplerConfig,
    TrainerConfig,
    leaves,
)


@dataclass
class PQLLossConfig(LossOptions, FQLLossConfig):
    """Hydra configuration of :class:`~torchrl_pql.PQLLoss`: torchrl's ``FQLLossConfig`` plus PQL's pieces
    (:class:`~torchrl_pql.options.LossOptions`)."""

    _target_: str = "torchrl_pql.config.make_pql_loss"


@dataclass
class PQLConfig(RunOptions):
    """A whole PQL run."""

    loss: PQLLossConfig = field(default_factory=PQLLossConfig)


# ----------------------------------------------------------------------------- leaves, overrides, checks


def apply(cfg: PQLConfig, *changes: dict[str, Any] | list[str]) -> PQLConfig:
    """``cfg`` with each of ``changes`` in turn (a dict of dotted paths, or Hydra-style ``key=value``
    strings), in one OmegaConf merge, type-checked and validated."""
    from omegaconf.errors import OmegaConfBaseException

    try:
        merged = OmegaConf.structured(cfg)
        for change in changes:
            if isinstance(change, dict):
                for key, value in change.items():
                    OmegaConf.update(merged, key, value, merge=True)  # a section's dict merges; a list is replaced
            else:
                merged = OmegaConf.merge(merged, OmegaConf.from_dotlist(list(change)))
        result = OmegaConf.to_object(merged)
    except OmegaConfBaseException as err:
        key = getattr(err, "full_key", None)
        raise ValueError(f"config: {key + ': ' if key else ''}{str(err).splitlines()[0]}") from None
    validate(result)
    return result


def validate(cfg: PQLConfig) -> None:
    """Choices and ranges, naming the key at fault (constructors check the rest)."""
    for path, f in leaves():
        value = get(cfg, path)
        choices = f.metadata.get("choices")
        if choices and value not in choices:
            raise ValueError(f"config: {path} must be one of {list(choices)}, got {value!r}")
    positive = ("trainer.steps", "data.batch_size", "logger.interval", "trainer.checkpoint_interval", "eval.interval", "trainer.keep_last")
    for path in positive:
        if get(cfg, path) < 1:
            raise ValueError(f"config: {path} must be positive, got {get(cfg, path)}")
    for path in ("eval.episodes", "trainer.online_steps", "data.anneal_steps", "eval.video_interval"):
        if get(cfg, path) < 0:
            raise ValueError(f"config: {path} must be >= 0, got {get(cfg, path)}")
    if cfg.eval.video_episodes < 1 or cfg.eval.video_size < 16:
        raise ValueError(f"config: eval.video_episodes must be >= 1 and eval.video_size >= 16, "
                         f"got {cfg.eval.video_episodes} and {cfg.eval.video_size}")
    if cfg.data.anneal_steps and not cfg.data.balanced_sampling:
        raise ValueError(f"config: data.anneal_steps ({cfg.data.anneal_steps}) anneals balanced sampling: "
                         "set data.balanced_sampling=true or data.anneal_steps=0")
    if not 0 < cfg.loss.gamma <= 1 or not 0 < cfg.trainer.tau <= 1:
        raise ValueError(f"config: loss.gamma and trainer.tau must be in (0, 1], got {cfg.loss.gamma}, {cfg.trainer.tau}")
    if cfg.optim.lr <= 0:
        raise ValueError(f"config: optim.lr must be > 0, got {cfg.optim.lr}")
    from torchrl_pql.jacobian import JacobianRegularizer
    from torchrl_pql.time_sampler import BetaTimeSampler

    # the constructors hold the ranges of their own arguments: asked now, before any data is loaded
    _check_arguments(BetaTimeSampler, "loss.time_sampler", dataclasses.asdict(cfg.loss.time_sampler))
    _check_arguments(JacobianRegularizer, "loss.jacobian_regularizer", dataclasses.asdict(cfg.loss.jacobian_regularizer))
    if cfg.loss.num_qvalue_nets < 1 or cfg.networks.num_flow_steps < 1 or min(cfg.networks.hidden_sizes, default=0) < 1:
        raise ValueError("config: loss.num_qvalue_nets, networks.num_flow_steps and every networks.hidden_sizes entry must be >= 1, "
                         f"got {cfg.loss.num_qvalue_nets}, {cfg.networks.num_flow_steps}, {cfg.networks.hidden_sizes}")
    import torch

    try:
        device = torch.device(cfg.trainer.device)
    except RuntimeError as err:
        raise ValueError(f"config: trainer.device {cfg.trainer.device!r} is not a torch device ({err})") from None
    if cfg.trainer.cudagraphs and device.type != "cuda":
        raise ValueError(f"config: trainer.cudagraphs needs a CUDA trainer.device, got {cfg.trainer.device!r}")


def _check_arguments(cls, section: str, kwargs: dict) -> None:
    """Builds ``cls(**kwargs)``; its ValueError ("Cls: name must ...") comes back naming the config key."""
    kwargs = {k: v for k, v in kwargs.items() if v is not None}  # None: the constructor's (or the variant's) default
    try:
        cls(**kwargs)
    except ValueError as err:
        text = str(err).split(": ", 1)[-1]
        name = text.split(" ", 1)[0]
        raise ValueError(f"config: {section}.{text}" if name in kwargs else f"config: {section}: {text}") from None


def get(cfg, path: str):
    """The value at a dotted path (``loss.jacobian_regularizer.weight``)."""
    return operator.attrgetter(path)(cfg)


def to_dict(cfg: PQLConfig) -> dict:
    return dataclasses.asdict(cfg)


def from_dict(values: dict, source: str = "config") -> PQLConfig:
    """The inverse of :func:`to_dict` (a saved ``config.json``), type-checked and validated; a key this version does
    not know, or a value of the wrong type or out of range, is one ValueError naming ``source`` and the keys."""
    from omegaconf.errors import OmegaConfBaseException

    from torchrl_pql import __version__

    known = set(_paths(to_dict(PQLConfig())))
    if unknown := [key for key in _paths(values) if key not in known]:
        raise ValueError(f"{source}: {', '.join(unknown)}: not known to torchrl_pql {__version__}")
    try:
        cfg = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(PQLConfig), values))
        validate(cfg)
    except (OmegaConfBaseException, ValueError) as err:
        key = getattr(err, "full_key", None)
        raise ValueError(f"{source}: {key + ': ' if key else ''}{str(err).splitlines()[0].removeprefix('config: ')}") from None
    return cfg


def read_config(path) -> PQLConfig:
    """A run directory's ``config.json`` (:func:`from_dict`), every fault one ValueError naming the file."""
    try:
        values = json.loads(pathlib.Path(path).read_text())
    except ValueError as err:
        raise ValueError(f"{path}: not JSON ({err})") from None
    if not isinstance(values, dict):
        raise ValueError(f"{path}: not a configuration (a JSON {type(values).__name__})")
    return from_dict(values, source=str(path))


def _paths(values: dict, prefix: str = ""):
    for key, value in values.items():
        yield from _paths(value, f"{prefix}{key}.") if isinstance(value, dict) and value else [prefix + str(key)]


# ----------------------------------------------------------------------------- builders


def _kwargs(section) -> dict:
    if dataclasses.is_dataclass(section):
        return dataclasses.asdict(section)
    return dict(OmegaConf.to_container(section) if OmegaConf.is_config(section) else section or {})


def make_pql_loss(*, variant: str = "pql", gamma: float = 0.99, flow_policy=None, actor_network=None, qvalue_network=None,
                  time_sampler=None, jacobian_regularizer=None, **kwargs) -> PQLLoss:
    """Builds a PQLLoss variant and its TD(0) value estimator with discount ``gamma``: the Hydra target of
    :class:`PQLLossConfig`; ``time_sampler`` and ``jacobian_regularizer`` are their configs (dataclass, dict or
    DictConfig)."""
    loss = PQLLoss.from_variant(variant, flow_policy, actor_network, qvalue_network, time_sampler=_kwargs(time_sampler),
                                jacobian_regularizer=_kwargs(jacobian_regularizer), **kwargs)
    loss.make_value_estimator(gamma=gamma)
    return loss


ConfigStore.instance().store(group="loss", name="pql", node=PQLLossConfig)
ConfigStore.instance().store(name="pql", node=PQLConfig)

__all__ = ["PQLConfig", "PQLLossConfig", "TimeSamplerConfig", "JacobianRegularizerConfig", "NetworksConfig", "OptimConfig",
           "DataConfig", "EvalConfig", "LoggerConfig", "TrainerConfig", "apply", "make_pql_loss"]
