import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_pql import make_pql_networks


def test_paper_defaults():
    flow, actor, critics = make_pql_networks(28, 5)
    assert len(critics) == 2
    assert flow.module.num_steps == 10
    linears = [m for m in flow.module.velocity_network if isinstance(m, nn.Linear)]
    assert [m.out_features for m in linears] == [512, 512, 512, 512, 5]
    assert linears[0].in_features == 28 + 5 + 1
    gelus = [m for m in flow.module.velocity_network if isinstance(m, nn.GELU)]
    assert len(gelus) == 4 and gelus[0].approximate == "none"  # exact GELU: faster on CPU than tanh
    critic_layers = list(critics[0].module.network)
    # LayerNorm follows the activation of every hidden layer.
    assert [type(m) for m in critic_layers[:3]] == [nn.Linear, nn.GELU, nn.LayerNorm]
    assert sum(isinstance(m, nn.LayerNorm) for m in critic_layers) == 4
    assert critic_layers[2].eps == 1e-6
    assert not any(isinstance(m, nn.LayerNorm) for m in actor.module.network)
    # Glorot-uniform kernels, zero biases, independently initialised critics.
    bound = (6 / (34 + 512)) ** 0.5
    assert linears[0].weight.abs().max() <= bound and (linears[0].bias == 0).all()
    assert not torch.equal(critics[0].module.network[0].weight, critics[1].module.network[0].weight)


def test_modules_run_on_tensordicts():
    flow, actor, critics = make_pql_networks(4, 2, hidden_sizes=[8])
    td = TensorDict(observation=torch.randn(3, 4), batch_size=[3])
    assert flow(td.clone())["action"].shape == (3, 2)
    action = actor(td.clone())["action"]
    assert action.shape == (3, 2) and action.abs().max() <= 1
    td["action"] = action
    assert critics[1](td)["state_action_value"].shape == (3, 1)


def test_activation_choice():
    flow, actor, critics = make_pql_networks(4, 2, hidden_sizes=[8], activation="gelu_tanh")
    for net in (flow.module.velocity_network, actor.module.network, critics[0].module.network):
        assert [m.approximate for m in net if isinstance(m, nn.GELU)] == ["tanh"]  # FQL's flax function
    x = torch.linspace(-6, 6, 10_001)
    gap = (nn.GELU()(x) - nn.GELU(approximate="tanh")(x)).abs().max()
    assert 1e-4 < gap < 5e-4  # the documented difference between the two
    with pytest.raises(ValueError, match="activation.*relu"):
        make_pql_networks(4, 2, activation="relu")


def test_policy_networks_are_torchrl_mlps_with_fqls_init_and_the_fast_jvp():
    from torchrl.modules import MLP

    from torchrl_pql.jacobian import supports_mlp_jvp
    from torchrl_pql.networks import mlp

    torch.manual_seed(0)
    flow, actor, critics = make_pql_networks(6, 3, hidden_sizes=[16, 16], activation="gelu_tanh")
    velocity = flow.module.velocity_network
    assert type(velocity) is MLP and type(actor.module.network) is MLP and supports_mlp_jvp(velocity)
    assert all(layer.approximate == "tanh" for layer in velocity if isinstance(layer, torch.nn.GELU))
    torch.manual_seed(0)
    reference = mlp(6 + 3 + 1, 3, [16, 16], activation="gelu_tanh")  # FQL's layers, built by hand
    assert list(velocity.state_dict()) == list(reference.state_dict())  # checkpoints keep their keys
    for a, b in zip(velocity.state_dict().values(), reference.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=0, atol=0)  # the same draws: a seed gives the same weights
    x = torch.randn(4, 10)
    torch.testing.assert_close(velocity(x), reference(x))
    # the critic's LayerNorm follows the activation (FQL), which torchrl's MLP cannot express
    assert [type(m).__name__ for m in critics[0].module.network][:3] == ["Linear", "GELU", "LayerNorm"]
