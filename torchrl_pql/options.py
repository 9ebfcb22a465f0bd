"""Every hyperparameter of a PQL run, declared once, with its default, help and choices.

Plain dataclasses that import nothing beyond the standard library, so that ``torchrl-pql --help`` builds its flags from
them without importing torch. :mod:`torchrl_pql.config` makes them the Hydra configuration (``PQLLossConfig`` adds
torchrl's ``FQLLossConfig``), and the core modules take their choices from here (``tests/test_config.py`` checks every
default against the constructor it feeds).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Optional

# The paper's ablations (Tables 4-6, Fig. 1 and 4): which PQL pieces each keeps, and its name in tables.
VARIANTS: dict[str, dict] = {
    "pql": {"beta_time": True, "penalty": "frobenius", "name": "PQL"},
    "no_pde": {"beta_time": True, "penalty": None, "name": "PQL-PDE"},
    "uniform_time": {"beta_time": False, "penalty": "frobenius", "name": "PQL-Beta"},
    "divergence": {"beta_time": True, "penalty": "divergence", "name": "PQL (Div)"},
    "fql": {"beta_time": False, "penalty": None, "name": "FQL"},
}
WEIGHTINGS = ("paper", "importance", "none")  # BetaTimeSampler's w_t
ESTIMATORS = ("hutchinson", "exact")  # JacobianRegularizer's
PROBES = ("gaussian", "rademacher")
TIME_MODES = ("uniform", "shared")
TARGETS = ("velocity", "endpoint")
ACTIVATIONS = ("gelu", "gelu_tanh")  # networks.ACTIVATIONS' keys
PAPER_HIDDEN_SIZES = (512, 512, 512, 512)
SCOPES = ("loss", "update", "graph")  # what make_update compiles
COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")
LOGGERS = ("csv", "wandb", "tensorboard", "none")
OPTIMIZERS = ("adam", "adamw")
EVAL_MODES = ("sync", "async")
CLUSTERS = ("local", "slurm", "debug")  # torchrl_pql.sweep's
GENERATED_ENVS = ("cube-single", "cube-double", "scene", "puzzle-3x3", "puzzle-4x4")  # torchrl-pql generate's
GENERATED_EPISODES = 1000  # an official-size play dataset
EVAL_EPISODES, EVAL_SEED = 50, 12345  # a finished run's evaluation (`torchrl-pql eval`, a sweep's final one)
SWEEP_VARIANTS = ("pql", "no_pde", "uniform_time", "fql")  # a sweep's default: PQL, two of its ablations, FQL


def arg(default, help: str, *, choices=None, flag: str | None = None, aliases: tuple[str, ...] = (), free_on_resume: bool = False,
        neutral: bool = False):
    """A config field with its help, its allowed values and its command-line flag(s).

    ``flag`` is the short ``--flag`` users type (default: the field name); the dotted path always works as an override.
    Mutable defaults are copied. ``free_on_resume``: a ``--resume`` may change it (the budget, evaluation, logging,
    device and speed settings); any other field must equal the run's (``torchrl_pql.rundir.check_resume``). ``neutral``:
    it changes no result either (speed, logging, places), so a sweep's stored result stands whatever its value
    (``torchrl_pql.sweep.NEUTRAL``); neutral fields are free on resume.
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
                            flag="jacobian-time-power", aliases=("jacobian-time-weight",))


@dataclass
class LossOptions:
    """:class:`~torchrl_pql.PQLLoss`'s settings (``config.PQLLossConfig`` adds torchrl's ``FQLLossConfig``)."""

    num_qvalue_nets: int = arg(2, "critics")
    alpha: float = arg(10.0, "distillation weight (FQL's per-task value by preset)")
    q_aggregation: str = arg("mean", "aggregation of the target critics", choices=("mean", "min"))
    normalize_q_loss: bool = arg(False, "divide the actor's Q loss by the detached mean |Q|")
    gamma: float = arg(0.99, "discount", aliases=("discount",))
    variant: str = arg("pql", "the method or one of the paper's ablations", choices=VARIANTS)
    time_sampler: TimeSamplerConfig = field(default_factory=TimeSamplerConfig)
    jacobian_regularizer: JacobianRegularizerConfig = field(default_factory=JacobianRegularizerConfig)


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
    compile_scope: str = arg("graph", "what is compiled: the loss and its gradient as one graph, the whole update function "
                             "in pieces (TorchRL's recipes) or the loss forward alone", choices=SCOPES, neutral=True)
    compile_mode: str = arg("default", "torch.compile mode (reduce-overhead: CUDA graphs on a GPU)", choices=COMPILE_MODES,
                            neutral=True)
    cudagraphs: bool = arg(False, "capture the update in a CUDA graph (tensordict's CudaGraphModule; CUDA only)", neutral=True)
    flush_denormal: bool = arg(True, "flush denormal floats to zero, as XLA does (they slow CPU kernels)", neutral=True)


@dataclass
class RunOptions:
    """A whole PQL run (``config.PQLConfig`` is it, with the loss section Hydra's)."""

    loss: LossOptions = field(default_factory=LossOptions)
    networks: NetworksConfig = field(default_factory=NetworksConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    data: DataConfig = field(default_factory=DataConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)


def leaves(cls=RunOptions, prefix: str = ""):
    """``(dotted path, dataclasses.Field)`` of every user-settable field, in declaration order (the
    fields with a help: not Hydra's internals, the modules passed at build time, or ``reduction``)."""
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(f.default_factory if f.default_factory is not dataclasses.MISSING else None):
            yield from leaves(f.default_factory, prefix + f.name + ".")
        elif "help" in f.metadata:
            yield prefix + f.name, f
