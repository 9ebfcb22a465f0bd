"""Networks with the paper's (Table 7) and FQL's defaults, as TorchRL modules."""
from __future__ import annotations

import functools
from collections.abc import Sequence

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP, FlowMatchingPolicy, OneStepPolicy

from torchrl_pql.options import PAPER_HIDDEN_SIZES

# "gelu" is the exact (erf) GELU; "gelu_tanh" its tanh approximation, flax's default and so FQL's exact function. They
# differ by at most 4.7e-4, but PyTorch's CPU kernel for the tanh form is slower (benchmarks/speed.py times both).
ACTIVATIONS = {"gelu": nn.GELU, "gelu_tanh": functools.partial(nn.GELU, approximate="tanh")}


def mlp(
    in_features: int,
    out_features: int,
    hidden_sizes: Sequence[int] = PAPER_HIDDEN_SIZES,
    *,
    layer_norm: bool = False,
    activation: str = "gelu",
) -> nn.Sequential:
    """GELU MLP with Glorot-uniform kernels and zero biases, as in FQL.

    LayerNorm's epsilon is 1e-6, flax's default, which FQL uses. With ``layer_norm`` a LayerNorm follows the activation
    of every hidden layer (FQL's critic). ``activation`` is ``"gelu"`` (exact) or ``"gelu_tanh"`` (see ``ACTIVATIONS``).
    """
    if activation not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
    layers: list[nn.Module] = []
    width = in_features
    for size in hidden_sizes:
        layers += [nn.Linear(width, size), ACTIVATIONS[activation]()]
        if layer_norm:
            layers.append(nn.LayerNorm(size, eps=1e-6))
        width = size
    layers.append(nn.Linear(width, out_features))
    return _glorot(nn.Sequential(*layers))


def _glorot(network: nn.Module) -> nn.Module:
    for layer in network.modules():
        if isinstance(layer, nn.Linear):
            nn.init.xavier_uniform_(layer.weight)
            nn.init.zeros_(layer.bias)
    return network


def policy_mlp(in_features: int, out_features: int, hidden_sizes: Sequence[int], *, layer_norm: bool = False,
               activation: str = "gelu") -> nn.Sequential:
    """The flow's and the one-step actor's network: torchrl's ``MLP`` with FQL's Glorot init.

    torchrl's MLP puts a norm layer before the activation and FQL after it, so with ``layer_norm`` (FQL's
    ``actor_layer_norm``) this is :func:`mlp` instead; the critics are always :func:`mlp` for that reason. Both build
    the same layers in the same order, so a seed gives the same weights either way.
    """
    if layer_norm or activation not in ACTIVATIONS:  # mlp raises on an unknown activation
        return mlp(in_features, out_features, hidden_sizes, layer_norm=layer_norm, activation=activation)
    return _glorot(MLP(in_features, out_features, num_cells=list(hidden_sizes), activation_class=nn.GELU,
                       activation_kwargs={"approximate": "tanh" if activation == "gelu_tanh" else "none"}))


class ConcatMLP(nn.Module):
    """An MLP over the concatenation of its inputs (the critic reads ``(s, a)``)."""

    def __init__(self, network: nn.Module) -> None:
        super().__init__()
        self.network = network

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.network(torch.cat(inputs, -1))


def make_pql_networks(
    observation_dim: int,
    action_dim: int,
    *,
    hidden_sizes: Sequence[int] = PAPER_HIDDEN_SIZES,
    critic_hidden_sizes: Sequence[int] | None = None,
    num_qvalue_nets: int = 2,
    num_flow_steps: int = 10,
    critic_layer_norm: bool = True,
    actor_layer_norm: bool = False,
    activation: str = "gelu",
    observation_key: NestedKey = "observation",
    action_key: NestedKey = "action",
    device: torch.device | str | None = None,
) -> tuple[FlowMatchingPolicy, OneStepPolicy, list[TensorDictModule]]:
    """Builds the flow policy, the one-step policy and the critics PQLLoss takes.

    Defaults follow the paper's Table 7 and FQL: GELU MLPs of ``[512, 512, 512, 512]``, Glorot-uniform init, LayerNorm
    in the critic, 2 independently initialised critics, 10 Euler steps. Time enters the velocity field as a raw scalar
    concatenated with ``(s, a_t)``. GELU is the exact one by default; ``activation="gelu_tanh"`` gives FQL's tanh form.

    Returns:
        ``(flow_policy, actor_network, critics)``, ``critics`` a list of ``num_qvalue_nets`` modules (``state_action_value``).
    """
    if observation_dim < 1 or action_dim < 1:
        raise ValueError(f"observation_dim and action_dim must be >= 1, got {observation_dim}, {action_dim}")
    critic_hidden_sizes = hidden_sizes if critic_hidden_sizes is None else critic_hidden_sizes
    flow_policy = FlowMatchingPolicy(
        policy_mlp(observation_dim + action_dim + 1, action_dim, hidden_sizes, layer_norm=actor_layer_norm, activation=activation),
        action_dim,
        num_flow_steps,
        in_keys=[observation_key],
        out_keys=[action_key],
    )
    actor_network = OneStepPolicy(
        policy_mlp(observation_dim + action_dim, action_dim, hidden_sizes, layer_norm=actor_layer_norm, activation=activation),
        action_dim,
        in_keys=[observation_key],
        out_keys=[action_key],
    )
    critics = [
        TensorDictModule(
            ConcatMLP(mlp(observation_dim + action_dim, 1, critic_hidden_sizes, layer_norm=critic_layer_norm, activation=activation)),
            in_keys=[observation_key, action_key],
            out_keys=["state_action_value"],
        )
        for _ in range(num_qvalue_nets)
    ]
    if device is not None:
        flow_policy, actor_network = flow_policy.to(device), actor_network.to(device)
        critics = [critic.to(device) for critic in critics]
    return flow_policy, actor_network, critics
