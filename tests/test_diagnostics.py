"""The flow diagnostics: exact where they can be checked by hand."""
import pytest
import torch

from helpers import ACT, OBS
from torchrl_pql import PQLLoss, make_pql_networks
from torchrl_pql.diagnostics import flow_diagnostics, plot, to_markdown


def _loss(constant_velocity=False, constant_actor=False):
    torch.manual_seed(0)
    flow, actor, critics = make_pql_networks(OBS, ACT, hidden_sizes=[32, 32])
    with torch.no_grad():
        if constant_velocity:
            flow.module.velocity_network[-1].weight.zero_()  # u(s, a_t, t) = bias
            flow.module.velocity_network[-1].bias.fill_(0.3)
        if constant_actor:
            actor.module.network[-1].weight.zero_()
    return PQLLoss(flow, actor, critics)


def _data(n=64):
    g = torch.Generator().manual_seed(1)
    return torch.randn(n, OBS, generator=g), torch.rand(n, ACT, generator=g) * 2 - 1


def test_a_constant_velocity_is_straight_and_moves_the_noise_rigidly():
    result = flow_diagnostics(_loss(constant_velocity=True, constant_actor=True), *_data())
    assert result["jacobian_norm_sq"] == [0.0] * len(result["t"])
    assert result["straightness"] == pytest.approx(0.0, abs=1e-10)
    assert result["flow_noise_sensitivity"] == pytest.approx(ACT)  # x_N = x_0 + const
    assert result["one_step_noise_sensitivity"] == pytest.approx(0.0, abs=1e-12)
    assert result["ideal"][0] == ACT and result["ideal"][-1] == pytest.approx(ACT / 0.05**2)


def test_flow_loss_and_action_error_of_a_constant_velocity_by_hand():
    """u = 0.3 everywhere: the loss at every t is E(0.3 - (a - x0))^2 and the action is x0 + 0.3,
    clipped to the action bounds [-1, 1] as the policy acts."""
    observation, action = _data()
    result = flow_diagnostics(_loss(constant_velocity=True), observation, action, times=(0.0, 0.9), seed=2)
    noise = torch.randn(action.shape, generator=torch.Generator().manual_seed(2))
    expected = (0.3 - (action - noise)).pow(2).mean().item()
    assert result["flow_loss"] == pytest.approx([expected, expected], rel=1e-5)
    assert ((noise + 0.3).abs() > 1).any()  # the clip matters here
    assert result["action_mse"] == pytest.approx(((noise + 0.3).clamp(-1, 1) - action).pow(2).mean().item(), rel=1e-5)


def test_jacobian_norm_is_the_exact_one_at_the_interpolant():
    loss = _loss()
    observation, action = _data(8)
    result = flow_diagnostics(loss, observation, action, times=(0.5,), seed=3)
    noise = torch.randn(action.shape, generator=torch.Generator().manual_seed(3))
    a_t = 0.5 * noise + 0.5 * action
    with loss.flow_policy_params.to_module(loss.flow_policy):
        model = loss.flow_policy.module
        jac = [torch.autograd.functional.jacobian(lambda a: model.velocity(o[None], a[None], torch.full((1, 1), 0.5))[0], a)
               for o, a in zip(observation, a_t)]
    assert result["jacobian_norm_sq"][0] == pytest.approx(torch.stack([j.pow(2).sum() for j in jac]).mean().item(), rel=1e-5)


def test_straightness_and_sensitivity_of_a_trained_free_flow_are_positive(tmp_path):
    results = [dict(flow_diagnostics(_loss(), *_data()), run="r", variant=v, step=1, jacobian_weight=0.0) for v in ("pql", "fql")]
    assert results[0]["straightness"] > 0 and results[0]["flow_noise_sensitivity"] > 0
    assert plot(results, tmp_path / "d.png").stat().st_size > 1000
    assert to_markdown(results).count("\n") == 4
