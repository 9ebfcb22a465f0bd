"""Hydra configuration for PQLLoss, registered beside TorchRL's loss configs.

Importing this module stores ``PQLLossConfig`` in Hydra's ConfigStore under
``loss=pql``, so a TorchRL Hydra application selects PQL with ``loss=pql``
and runs it through ``FQLTrainer`` unchanged.
"""
from __future__ import annotations

from dataclasses import dataclass

from hydra.core.config_store import ConfigStore
from torchrl.trainers.algorithms.configs.objectives import FQLLossConfig

from torchrl_pql.loss import PQLLoss


@dataclass
class PQLLossConfig(FQLLossConfig):
    """Hydra configuration for :class:`~torchrl_pql.PQLLoss` (one of its variants)."""

    variant: str = "pql"
    jacobian_weight: float = 0.015
    num_probes: int | None = None
    estimator: str = "hutchinson"
    probe: str = "gaussian"
    regularizer_time: str = "uniform"
    jacobian_batch_fraction: float = 1.0
    jacobian_per_coordinate: bool = True
    beta_alpha: float = 3.0
    beta_beta: float | None = None
    weighting: str = "paper"
    _target_: str = "torchrl_pql.configs.make_pql_loss"


def make_pql_loss(*, variant="pql", gamma=0.99, flow_policy=None, actor_network=None, qvalue_network=None, **kwargs) -> PQLLoss:
    """Builds a PQLLoss variant and its TD(0) value estimator with discount ``gamma``."""
    loss = PQLLoss.from_variant(variant, flow_policy, actor_network, qvalue_network, **kwargs)
    loss.make_value_estimator(gamma=gamma)
    return loss


ConfigStore.instance().store(group="loss", name="pql", node=PQLLossConfig)
