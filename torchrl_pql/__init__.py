"""torchrl_pql: PDE-regularized Q-learning (PQL) for TorchRL."""
from torchrl_pql.jacobian import JacobianRegularizer
from torchrl_pql.loss import PQLLoss, VARIANTS
from torchrl_pql.networks import make_pql_networks, mlp
from torchrl_pql.time_sampler import BetaTimeSampler

__version__ = "0.1.0"

__all__ = [
    "BetaTimeSampler",
    "JacobianRegularizer",
    "PQLLoss",
    "VARIANTS",
    "make_pql_networks",
    "mlp",
]
