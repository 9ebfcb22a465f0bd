"""torchrl_pql: PDE-regularized Q-learning (PQL) for TorchRL.

The core (``pip install torchrl_pql``: torch, torchrl, tensordict, numpy) is the names up to ``make_update``; the
application (data hubs, trainer, CLI, sweeps, study, diagnostics, videos) needs the extras (``pip install
"torchrl_pql[all]"``). ``import torchrl_pql`` imports nothing until a name is used and changes nothing in torchrl;
``import torchrl_pql.data`` registers the ``ogbench:`` prefix of torchrl's ``load_dataset``.

PQLLoss(flow_policy, actor_network, qvalue_network, *, num_qvalue_nets=2, alpha=10.0, q_aggregation="mean", normalize_q_loss=False,
        reduction="mean", time_sampler=BetaTimeSampler(3.0), jacobian_regularizer=JacobianRegularizer())
    the objective: outputs ``loss_flow``, ``loss_pde``, ``loss_actor``, ``loss_qvalue`` and diagnostics
    (``jacobian_norm_sq``, ``time_weight``); ``flow_loss`` (eq. 11) returns FQLLoss's type, ``pde_loss`` (L_PDE, eq. 7,
    9) returns ``(loss, metadata)``; with both PQL pieces ``None`` it equals ``FQLLoss`` exactly (tested)

PQLLoss.from_variant(variant, flow_policy, actor_network, qvalue_network, time_sampler={...}, jacobian_regularizer={...})
    the paper's ablations: ``pql``, ``no_pde`` (PQL-PDE), ``uniform_time`` (PQL-Beta), ``divergence`` (PQL with Div), ``fql``

BetaTimeSampler(alpha=3.0, beta=None, weighting="paper")
    ``sample(shape)`` returns ``(time, weight)``; weighting ``paper``, ``importance`` (Prop. 1) or ``none``

JacobianRegularizer(weight=0.015, num_probes=1, estimator="hutchinson", probe="gaussian", penalty="frobenius",
                    time="uniform", batch_fraction=1.0, per_coordinate=True, warmup_steps=0, target="velocity", time_power=0.0)
    the penalty (``target="endpoint"``: ``||I + (1 - t) du/da_t||²``; ``time_power`` p: weighted by ``(1 - t)^p``); the
    JVP of Linear/GELU/LayerNorm velocity MLPs (``nn.Sequential`` or torchrl's ``MLP``) is plain autograd ops
    (``mlp_jvp``, equal to ``torch.func.jvp``, compilable); other networks use ``torch.func.jvp``, with a warning

make_pql_networks(observation_dim, action_dim, *, hidden_sizes=(512,)*4, activation="gelu", ...)
    ``FlowMatchingPolicy``, ``OneStepPolicy``, 2 LayerNorm critics, FQL's initialisation

make_update(loss, optimizer, target_updater, *, compile=True, mode="default", cudagraphs=False)
    one function for the loss, its backward, the optimizer step and the target update, compiled whole; it never reads
    a tensor on the host (``check()`` names a non-finite step)

torchrl_pql.config.PQLConfig
    the one configuration: ``loss`` (torchrl's ``FQLLossConfig`` + ``variant``, ``time_sampler``,
    ``jacobian_regularizer``), ``networks``, ``optim``, ``data``, ``eval``, ``logger``, ``trainer``; in Hydra's
    ConfigStore as ``pql`` (and ``loss=pql``)

torchrl_pql.runs.configure_and_load(dataset, overrides=()) -> (cfg, dataset); torchrl_pql.trainer.train(cfg, dataset)
    the CLI's ``train`` from Python; ``runs.load_run`` and ``runs.evaluate_run`` read a run directory

torchrl_pql.trainer.make_trainer(cfg, dataset)
    (``cfg.trainer.run_dir`` set) a ``PQLTrainer``: torchrl's ``OfflineToOnlineTrainer`` with PQL's stepper and hooks
    (``torchrl_pql.hooks``) and, online, the collector and buffer of ``torchrl_pql.online``

load_policy(run_dir, *, best=False, seed=0, data_dir=None, return_env=False)
    a run's trained one-step policy as its evaluation runs it (a ``TensorDictModule``, actions in [-1, 1]); with
    ``return_env`` also the dataset's torchrl env, whose ``ActionScaling`` maps them to the environment's bounds:
    ``policy, env = load_policy(run, return_env=True); env.rollout(1000, policy)``

torchrl_pql.video.record(actor_network, dataset, directory, *, episodes=4, seed=0, size=160)
    episodes rendered headless (``_compat.headless_mujoco_gl``), one mp4 each (imageio's FFmpeg, the ``[video]``
    extra) or gif, named with its success and return (``eval --video``; ``eval.video_interval`` films training)

torchrl_pql.sweep, torchrl_pql.study, torchrl_pql.diagnostics
    submitit sweeps; rliable aggregation (IQM, CIs, profiles); the flow's Jacobian over t, path straightness, noise
    sensitivity
"""
import importlib

__version__ = "0.1.0"

# name -> the module that defines it. Nothing is imported until a name is used, so that the CLI's
# ``--help`` needs no torch and ``import torchrl_pql`` alone changes nothing (no dataset registry entry:
# ``torchrl_pql.data`` adds ``ogbench:`` where data is asked for). The core names need torch, torchrl
# and tensordict only; ``load_policy`` and ``OGBenchExperienceReplay`` are the application's (its extras).
_NAMES = {
    "BetaTimeSampler": "time_sampler",
    "JacobianRegularizer": "jacobian",
    "PQLLoss": "loss",
    "VARIANTS": "options",
    "make_pql_networks": "networks",
    "make_update": "update",
    "load_policy": "runs",
    "OGBenchExperienceReplay": "data.ogbench",
}
__all__ = sorted(_NAMES)


def __getattr__(name: str):
    if name not in _NAMES:
        raise AttributeError(f"module 'torchrl_pql' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"torchrl_pql.{_NAMES[name]}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted([*globals(), *_NAMES])
