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


def _forward_by_hand(network, x, approximate="none"):
    """``network`` (Linear, GELU and LayerNorm layers) applied layer by layer with torch.nn.functional."""
    import torch.nn.functional as F

    for layer in network:
        if isinstance(layer, nn.Linear):
            x = x @ layer.weight.T + layer.bias
        elif isinstance(layer, nn.GELU):
            x = F.gelu(x, approximate=approximate)
        else:
            x = F.layer_norm(x, layer.normalized_shape, layer.weight, layer.bias, eps=1e-6)
    return x


def test_modules_run_on_tensordicts():
    # Each module reads and writes the keys the loss uses, and computes, from the seeded noise,
    # what FQL does: the flow 10 Euler steps of u(s, x, k / 10) from x0 ~ N(0, I), clipped to
    # [-1, 1]; the actor clip(mu(s, z)); each critic Q(s, a) on the concatenation (s, a).
    torch.manual_seed(0)
    flow, actor, critics = make_pql_networks(4, 2, hidden_sizes=[8])
    td = TensorDict(observation=5 * torch.randn(3, 4), batch_size=[3])  # large enough that some actions clip
    obs = td["observation"]
    with torch.no_grad():
        torch.manual_seed(1)
        flow_action = flow(td.clone())["action"]
        torch.manual_seed(1)
        x = torch.randn(3, 2)
        for k in range(10):
            x = x + _forward_by_hand(flow.module.velocity_network, torch.cat([obs, x, torch.full((3, 1), k / 10)], -1)) / 10
        torch.testing.assert_close(flow_action, x.clamp(-1, 1))
        torch.manual_seed(2)
        action = actor(td.clone())["action"]
        torch.manual_seed(2)
        unclipped = _forward_by_hand(actor.module.network, torch.cat([obs, torch.randn(3, 2)], -1))
        torch.testing.assert_close(action, unclipped.clamp(-1, 1))
        assert (unclipped.abs() > 1).any() and action.abs().max() <= 1  # the clip was needed
        td["action"] = action
        for critic in critics:
            value = critic(td.clone())["state_action_value"]
            torch.testing.assert_close(value, _forward_by_hand(critic.module.network, torch.cat([obs, action], -1)))
            assert value.shape == (3, 1)


def test_activation_choice():
    # "gelu_tanh" puts the tanh GELU in every network and changes nothing else: a seed gives the
    # same weights as with "gelu", and each network computes the tanh form, not the exact one.
    torch.manual_seed(0)
    flow, actor, critics = make_pql_networks(4, 2, hidden_sizes=[8], activation="gelu_tanh")
    torch.manual_seed(0)
    exact = make_pql_networks(4, 2, hidden_sizes=[8])
    nets = (flow.module.velocity_network, actor.module.network, critics[0].module.network)
    exact_nets = (exact[0].module.velocity_network, exact[1].module.network, exact[2][0].module.network)
    x = 3 * torch.randn(64, 7)
    for net, reference, width in zip(nets, exact_nets, (7, 6, 6)):
        assert [m.approximate for m in net if isinstance(m, nn.GELU)] == ["tanh"]  # FQL's flax function
        for a, b in zip(net.state_dict().values(), reference.state_dict().values(), strict=True):
            assert torch.equal(a, b)
        with torch.no_grad():
            out = net(x[:, :width])
            torch.testing.assert_close(out, _forward_by_hand(net, x[:, :width], approximate="tanh"))
            assert not torch.allclose(out, _forward_by_hand(net, x[:, :width]), rtol=0, atol=1e-7)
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
