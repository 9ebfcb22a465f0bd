"""The one configuration: its defaults are the constructors', the CLI and Hydra derive from it."""
import dataclasses
import inspect

import pytest

from torchrl_pql import BetaTimeSampler, JacobianRegularizer, PQLLoss, make_pql_networks
from torchrl_pql.cli import build_parser
from torchrl_pql.config import (
    JacobianRegularizerConfig,
    NetworksConfig,
    PQLConfig,
    PQLLossConfig,
    TimeSamplerConfig,
    apply,
    from_dict,
    leaves,
    make_pql_loss,
    to_dict,
)
from torchrl_pql.presets import EMBEDDED_DEFAULT, TASK_PRESETS


def defaults(fn):
    return {k: p.default for k, p in inspect.signature(fn).parameters.items() if p.default is not inspect.Parameter.empty}


@pytest.mark.parametrize(
    "config,constructor,exceptions",
    [
        (TimeSamplerConfig, BetaTimeSampler.__init__, ()),
        (JacobianRegularizerConfig, JacobianRegularizer.__init__, ("num_probes",)),  # None: the variant's (1 or 2)
        (PQLLossConfig, PQLLoss.__init__, ("time_sampler", "jacobian_regularizer")),  # nested configs
        (NetworksConfig, make_pql_networks, ()),
    ],
)
def test_config_defaults_equal_the_constructors(config, constructor, exceptions):
    expected = defaults(constructor)
    checked = 0
    for f in dataclasses.fields(config()):
        if f.name in expected and f.name not in exceptions:
            value = getattr(config(), f.name)
            assert value == expected[f.name] or list(value) == list(expected[f.name]), f.name
            checked += 1
    assert checked >= 3
    assert defaults(make_pql_loss)["gamma"] == PQLLossConfig().gamma


def test_num_probes_none_is_the_regularizers_default(networks):
    loss = make_pql_loss(flow_policy=networks[0], actor_network=networks[1], qvalue_network=networks[2])
    assert loss.jacobian_regularizer.num_probes == defaults(JacobianRegularizer.__init__)["num_probes"]
    div = make_pql_loss(variant="divergence", flow_policy=networks[0], actor_network=networks[1], qvalue_network=networks[2])
    assert div.jacobian_regularizer.num_probes == 2


def test_every_field_has_one_flag_with_its_choices_and_help():
    parser = build_parser()
    train = parser._subparsers._group_actions[0].choices["train"]
    actions = {a.dest: a for a in train._actions}
    for path, f in leaves():
        if path == "data.dataset":
            continue
        assert path in actions, path
        assert actions[path].help.startswith(f.metadata["help"])
        if f.metadata["choices"]:
            assert tuple(actions[path].choices) == f.metadata["choices"]
    args = parser.parse_args(["train", "--beta-beta", "2.5", "--discount", "0.9", "--jacobian-weight", "0.02"])
    assert (getattr(args, "loss.time_sampler.beta"), getattr(args, "loss.gamma")) == (2.5, 0.9)


def test_overrides_are_type_checked_and_named():
    cfg = apply(PQLConfig(), ["loss.jacobian_regularizer.weight=0.01", "networks.hidden_sizes=[64,64]"])
    assert cfg.loss.jacobian_regularizer.weight == 0.01 and cfg.networks.hidden_sizes == [64, 64]
    with pytest.raises(ValueError, match="loss.jacobian_regularizer.wieght"):
        apply(PQLConfig(), ["loss.jacobian_regularizer.wieght=0.01"])
    with pytest.raises(ValueError, match="trainer.steps"):
        apply(PQLConfig(), ["trainer.steps=many"])
    with pytest.raises(ValueError, match="loss.variant must be one of"):
        apply(PQLConfig(), {"loss.variant": "pqll"})
    assert from_dict(to_dict(cfg)) == cfg


def test_presets_name_real_config_fields():
    paths = {path for path, _ in leaves()}
    for _, overrides in TASK_PRESETS + [("embedded", EMBEDDED_DEFAULT)]:
        assert set(overrides) <= paths, set(overrides) - paths
        apply(PQLConfig(), overrides)


def test_hydra_composes_the_whole_run():
    from hydra import compose, initialize

    import torchrl_pql.config  # noqa: F401  (registers "pql")

    with initialize(version_base=None, config_path=None):
        cfg = compose(config_name="pql", overrides=["loss.jacobian_regularizer.weight=0.02", "trainer.steps=10"])
    assert cfg.loss.jacobian_regularizer.weight == 0.02 and cfg.trainer.steps == 10 and cfg.loss.variant == "pql"


def test_the_documented_defaults_as_values():
    """The README and the package docstring name these; config and constructor could change together
    unnoticed by the test above."""
    cfg, loss_defaults = PQLConfig(), defaults(PQLLoss.__init__)
    regularizer, sampler = cfg.loss.jacobian_regularizer, cfg.loss.time_sampler
    assert (cfg.loss.variant, cfg.loss.alpha, loss_defaults["alpha"], cfg.loss.num_qvalue_nets, cfg.loss.gamma) == ("pql", 10.0, 10.0, 2, 0.99)
    assert (regularizer.weight, regularizer.num_probes, regularizer.estimator, regularizer.probe) == (0.015, None, "hutchinson", "gaussian")
    assert (regularizer.time, regularizer.per_coordinate, regularizer.target, regularizer.time_power) == ("uniform", True, "velocity", 0.0)
    assert (sampler.alpha, sampler.beta, sampler.weighting) == (3.0, None, "paper")
    assert cfg.networks.hidden_sizes == [512] * 4 and cfg.networks.activation == "gelu"
    assert (cfg.optim.name, cfg.optim.lr, cfg.data.batch_size, cfg.trainer.tau, cfg.trainer.steps) == ("adamw", 3e-4, 256, 0.005, 1_000_000)
    assert (cfg.eval.episodes, cfg.eval.interval) == (50, 100_000)
    penalty = JacobianRegularizer()
    assert (penalty.weight, penalty.num_probes, penalty.penalty, penalty.per_coordinate) == (0.015, 1, "frobenius", True)
