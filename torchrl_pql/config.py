"""The one configuration of a PQL run: nested dataclasses named like the constructors' arguments.

Each hyperparameter is declared once, here, with its default and help. The
command line (``torchrl_pql.cli``), Hydra (``ConfigStore``: ``loss=pql`` and
the whole run as ``pql``) and the Python API derive from it, and
``tests/test_config.py`` checks every default against the constructor it
feeds (``inspect.signature``).

- ``loss``: :class:`PQLLossConfig`, torchrl's ``FQLLossConfig`` plus the variant,
  ``time_sampler`` (:class:`~torchrl_pql.BetaTimeSampler`) and
  ``jacobian_regularizer`` (:class:`~torchrl_pql.JacobianRegularizer`);
- ``networks``: :func:`~torchrl_pql.make_pql_networks`;
- ``optim``, ``data``, ``eval``, ``logger``, ``trainer``: the optimizer, the
  dataset and replay sampling, evaluation, logging and the training run.

Overrides are OmegaConf dot-lists (``loss.jacobian_regularizer.weight=0.01``),
as in a Hydra application; presets (``torchrl_pql.presets``) are such
overrides, as data.
"""
from __future__ import annotations

import dataclasses
import operator
from dataclasses import dataclass, field
from typing import Any, Optional

from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf
from torchrl.trainers.algorithms.configs.objectives import FQLLossConfig

from torchrl_pql.jacobian import ESTIMATORS, PROBES, TARGETS, TIME_MODES
from torchrl_pql.loss import PQLLoss, VARIANTS
from torchrl_pql.networks import ACTIVATIONS, PAPER_HIDDEN_SIZES
from torchrl_pql.time_sampler import WEIGHTINGS
from torchrl_pql.update import SCOPES

COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")
LOGGERS = ("csv", "wandb", "tensorboard", "none")
OPTIMIZERS = ("adam", "adamw")
EVAL_MODES = ("sync", "async")


MODULES = ("flow_policy", "actor_network", "qvalue_network")  # PQLLossConfig's fields given at build time


def arg(default, help: str, *, choices=None, flag: str | None = None, aliases: tuple[str, ...] = (), free_on_resume: bool = False,
        neutral: bool = False):
    """A config field with its help, its allowed values and its command-line flag(s).

    ``flag`` is the short ``--flag`` users type (default: the field name); the
    dotted path always works as an override. Mutable defaults are copied.
    ``free_on_resume``: a ``--resume`` may change it (the budget, evaluation, logging, device and
    speed settings); any other field must equal the run's (``torchrl_pql.rundir.check_resume``).
    ``neutral``: it changes no result either (speed, logging, places), so a sweep's stored result
    stands whatever its value (``torchrl_pql.sweep.NEUTRAL``); neutral fields are free on resume.
    """
    metadata = {"help": help, "choices": tuple(choices) if choices else None, "flag": flag, "aliases": aliases,
                "free_on_resume": free_on_resume or neutral, "neutral": neutral}
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=metadata)
    return field(default=default, metadata=metadata)


@dataclass
class TimeSamplerConfig:
    """:class:`~torchrl_pql.BetaTimeSampler`: t ~ Beta(alpha, beta), BC weight w_t (eq. 11)."""

    alpha: float = arg(3.0, "Beta(a, b) time sampling: a (paper: 3; 1 is uniform)", flag="beta-alpha")
    beta: Optional[float] = arg(None, "Beta(a, b): b (default: equal to a)", flag="beta-beta")
    weighting: str = arg("paper", "BC weight w_t", choices=WEIGHTINGS)


@dataclass
class JacobianRegularizerConfig:
    """:class:`~torchrl_pql.JacobianRegularizer`: lambda E||du/da_t||_F^2 by Hutchinson probes (eq. 7, 9)."""

    weight: float = arg(0.015, "lambda of the Jacobian penalty (eq. 7)", flag="jacobian-weight")
    num_probes: Optional[int] = arg(None, "Hutchinson probes per sample (default: 1; 2 for divergence)")
    estimator: str = arg("hutchinson", "penalty estimator", choices=ESTIMATORS)
    probe: str = arg("gaussian", "Hutchinson probe distribution", choices=PROBES)
    time: str = arg("uniform", "where the penalty is evaluated: uniform t (section 4.2) or shared with the BC term (Algorithm 1)",
                    choices=TIME_MODES, flag="regularizer-time")
    batch_fraction: float = arg(1.0, "share of the batch the penalty is estimated on (1 = all)", flag="jacobian-batch-fraction")
    per_coordinate: bool = arg(True, "average the penalty over action coordinates like the flow loss", flag="jacobian-per-coordinate")
    warmup_steps: int = arg(0, "gradient steps over which lambda ramps up from 0 (0: constant, the paper's)", flag="jacobian-warmup")
    target: str = arg("velocity", "what is penalised: the velocity's Jacobian (the paper's) or the endpoint prediction's, "
                      "||I + (1 - t) du/da_t||^2, which is zero for the ideal flow", choices=TARGETS, flag="jacobian-target")
    time_power: float = arg(0.0, "weight each sample's penalty by (1 - t)^p, p this value (0: none, the paper's)",
                            flag="jacobian-time-weight")


@dataclass
class PQLLossConfig(FQLLossConfig):
    """Hydra configuration of :class:`~torchrl_pql.PQLLoss`: torchrl's ``FQLLossConfig`` plus PQL's pieces."""

    variant: str = arg("pql", "the method or one of the paper's ablations", choices=VARIANTS)
    num_qvalue_nets: int = arg(2, "critics")
    alpha: float = arg(10.0, "distillation weight (FQL's per-task value by preset)")
    q_aggregation: str = arg("mean", "aggregation of the target critics", choices=("mean", "min"))
    normalize_q_loss: bool = arg(False, "divide the actor's Q loss by the detached mean |Q|")
    gamma: float = arg(0.99, "discount", aliases=("discount",))
    time_sampler: TimeSamplerConfig = field(default_factory=TimeSamplerConfig)
    jacobian_regularizer: JacobianRegularizerConfig = field(default_factory=JacobianRegularizerConfig)
    _target_: str = "torchrl_pql.config.make_pql_loss"


@dataclass
class NetworksConfig:
    """:func:`~torchrl_pql.make_pql_networks` (paper Table 7; FQL's initialisation)."""

    hidden_sizes: list = arg(list(PAPER_HIDDEN_SIZES), "MLP widths of every network")
    activation: str = arg("gelu", "gelu (exact) or gelu_tanh (FQL's; slower on CPU)", choices=ACTIVATIONS)
    num_flow_steps: int = arg(10, "Euler steps of the flow policy", flag="flow-steps")


@dataclass
class OptimConfig:
    """One optimizer over every network, as in FQL."""

    name: str = arg("adamw", "adamw (the paper) or adam (FQL)", choices=OPTIMIZERS, flag="optimizer")
    lr: float = arg(3e-4, "learning rate")
    weight_decay: float = arg(0.0, "weight decay")


@dataclass
class DataConfig:
    """The dataset and how it is sampled."""

    dataset: Optional[str] = arg(None, "ogbench:<name>, minari:<id>, d4rl:<name> or an OGBench .npz path")
    task: Optional[int] = arg(None, "OGBench evaluation task 1-5 (default: the dataset's)")
    batch_size: int = arg(256, "transitions per gradient step")
    data_dir: Optional[str] = arg(None, "dataset cache (default $TORCHRL_PQL_DATA or ~/.cache/torchrl_pql)", neutral=True)
    balanced_sampling: bool = arg(False, "online phase: half of each batch offline, half online (FQL's balanced_sampling); "
                                  "off: uniform over offline plus online transitions")
    anneal_steps: int = arg(0, "balanced sampling: the offline half decays linearly to 0 over this many online steps "
                            "(torchrl's OfflineToOnlineAnnealHook; 0: fixed, as in FQL)")


@dataclass
class EvalConfig:
    """Evaluation of the one-step policy through torchrl's ``Evaluator``."""

    interval: int = arg(100_000, "gradient steps between evaluations", flag="eval-interval", free_on_resume=True)
    episodes: int = arg(50, "episodes per evaluation (0: none)", flag="eval-episodes", free_on_resume=True)
    mode: str = arg("sync", "sync pauses training; async evaluates in a thread while training goes on",
                    choices=EVAL_MODES, flag="eval-mode", neutral=True)
    video_interval: int = arg(0, "gradient steps between videos of the policy, into the run's videos/ and to a wandb or "
                              "tensorboard logger (0: none)", flag="video-interval", neutral=True)
    video_episodes: int = arg(1, "episodes per video step", flag="video-episodes", neutral=True)
    video_size: int = arg(160, "video frames' width and height in pixels", flag="video-size", neutral=True)


@dataclass
class LoggerConfig:
    """Scalars (torchrl loggers), the progress bar and ``metrics.json``."""

    backend: str = arg("csv", "csv, wandb (offline without a network), tensorboard or none", choices=LOGGERS, flag="logger",
                       neutral=True)
    interval: int = arg(1000, "gradient steps between logged rows", flag="log-interval", neutral=True)
    progress: bool = arg(True, "show a progress bar", neutral=True)


@dataclass
class TrainerConfig:
    """The run: torchrl's ``OfflineToOnlineTrainer`` (``FQLTrainer``'s base) with PQL's hooks."""

    steps: int = arg(1_000_000, "gradient steps (offline)", free_on_resume=True)
    online_steps: int = arg(0, "then online fine-tuning: environment steps through a torchrl collector, "
                            "one gradient step each (FQL's online_steps; 0: offline only)", free_on_resume=True)
    seed: int = arg(0, "seed of torch, NumPy and Python")
    device: str = arg("cpu", "torch device", neutral=True)
    tau: float = arg(0.005, "target critic Polyak rate")
    checkpoint_interval: int = arg(50_000, "gradient steps between checkpoints", neutral=True)
    keep_last: int = arg(2, "newest checkpoints kept (the best evaluation is kept too)", neutral=True)
    run_dir: Optional[str] = arg(None, "where logs, checkpoints, metrics and plots go", neutral=True)
    threads: Optional[int] = arg(None, "torch CPU threads", neutral=True)
    compile: bool = arg(False, "torch.compile the update (eager if inductor fails)", neutral=True)
    compile_scope: str = arg("update", "what is compiled: the whole update function (TorchRL's recipes) or the loss forward alone",
                             choices=SCOPES, neutral=True)
    compile_mode: str = arg("default", "torch.compile mode (reduce-overhead: CUDA graphs on a GPU)", choices=COMPILE_MODES,
                            neutral=True)
    cudagraphs: bool = arg(False, "capture the update in a CUDA graph (tensordict's CudaGraphModule; CUDA only)", neutral=True)
    flush_denormal: bool = arg(True, "flush denormal floats to zero, as XLA does (they slow CPU kernels)", neutral=True)


@dataclass
class PQLConfig:
    """A whole PQL run."""

    loss: PQLLossConfig = field(default_factory=PQLLossConfig)
    networks: NetworksConfig = field(default_factory=NetworksConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    data: DataConfig = field(default_factory=DataConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)


# ----------------------------------------------------------------------------- leaves, overrides, checks


def leaves(cls=PQLConfig, prefix: str = ""):
    """``(dotted path, dataclasses.Field)`` of every user-settable field, in declaration order."""
    for f in dataclasses.fields(cls):
        if f.name.startswith("_") or f.name in MODULES or f.name == "reduction":
            continue  # Hydra internals, modules passed at build time, and reduction (the trainer needs "mean")
        if dataclasses.is_dataclass(f.default_factory if f.default_factory is not dataclasses.MISSING else None):
            yield from leaves(f.default_factory, prefix + f.name + ".")
        elif "help" in f.metadata:
            yield prefix + f.name, f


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


def from_dict(values: dict) -> PQLConfig:
    """The inverse of :func:`to_dict` (a saved ``config.json``), type-checked."""
    return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(PQLConfig), values))


# ----------------------------------------------------------------------------- builders


def _kwargs(section) -> dict:
    if dataclasses.is_dataclass(section):
        return dataclasses.asdict(section)
    return dict(OmegaConf.to_container(section) if OmegaConf.is_config(section) else section or {})


def make_pql_loss(*, variant: str = "pql", gamma: float = 0.99, flow_policy=None, actor_network=None, qvalue_network=None,
                  time_sampler=None, jacobian_regularizer=None, **kwargs) -> PQLLoss:
    """Builds a PQLLoss variant and its TD(0) value estimator with discount ``gamma``.

    The Hydra target of :class:`PQLLossConfig`; ``time_sampler`` and
    ``jacobian_regularizer`` are their configs (dataclass, dict or DictConfig).
    """
    loss = PQLLoss.from_variant(variant, flow_policy, actor_network, qvalue_network, time_sampler=_kwargs(time_sampler),
                                jacobian_regularizer=_kwargs(jacobian_regularizer), **kwargs)
    loss.make_value_estimator(gamma=gamma)
    return loss


ConfigStore.instance().store(group="loss", name="pql", node=PQLLossConfig)
ConfigStore.instance().store(name="pql", node=PQLConfig)

__all__ = [
    "PQLConfig",
    "PQLLossConfig",
    "TimeSamplerConfig",
    "JacobianRegularizerConfig",
    "NetworksConfig",
    "OptimConfig",
    "DataConfig",
    "EvalConfig",
    "LoggerConfig",
    "TrainerConfig",
    "apply",
    "make_pql_loss",
]
