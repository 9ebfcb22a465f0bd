"""torchrl_pql: PDE-regularized Q-learning (PQL) for TorchRL."""
from torchrl_pql.jacobian import JacobianRegularizer
from torchrl_pql.loss import PQLLoss, VARIANTS
from torchrl_pql.networks import make_pql_networks
from torchrl_pql.time_sampler import BetaTimeSampler
from torchrl_pql.update import make_update
from torchrl_pql.data import OGBenchExperienceReplay, register as _register_datasets

_register_datasets()  # torchrl.data.datasets.load_dataset("ogbench:<name>")

__version__ = "0.1.0"

__all__ = [
    "BetaTimeSampler",
    "JacobianRegularizer",
    "OGBenchExperienceReplay",
    "PQLLoss",
    "VARIANTS",
    "make_pql_networks",
    "make_update",
]
