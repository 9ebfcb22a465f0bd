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


def test_straightness_and_noise_sensitivities_are_the_hand_computed_ones(tmp_path):
    """On a free (untrained, nonlinear) flow: the Euler path of u(s, x_k, k / 10) from the seeded
    x0, its straightness sum_k ||v_{k+1} - v_k||^2 (and over ||x_N - x0||^2), the clipped action's
    error, and ||d x_N / d x0||_F^2 and ||d mu(s, z) / d z||_F^2 by torch.func's per-sample jacrev."""
    loss, (observation, action) = _loss(), _data()
    result = flow_diagnostics(loss, observation, action, times=(0.0, 0.5, 0.95), seed=4)
    generator = torch.Generator().manual_seed(4)
    noise, z = torch.randn(action.shape, generator=generator), torch.randn(action.shape, generator=generator)
    with loss.flow_policy_params.to_module(loss.flow_policy):
        model = loss.flow_policy.module

        def path(o, x):  # one sample's velocities and endpoint
            velocities = []
            for k in range(10):
                velocities.append(model.velocity(o, x, torch.full((*x.shape[:-1], 1), k / 10)))
                x = x + velocities[-1] / 10
            return torch.stack(velocities, -2), x

        with torch.no_grad():
            velocities, end = path(observation, noise)
        flow_jac = torch.func.vmap(torch.func.jacrev(lambda o, x: path(o, x)[1], argnums=1))(observation, noise)  # [B, d, d]
    with loss.actor_network_params.to_module(loss.actor_network):
        mu = loss.actor_network.module
        actor_jac = torch.func.vmap(torch.func.jacrev(lambda o, e: mu(o, e, clamp=False), argnums=1))(observation, z)
    change = (velocities[:, 1:] - velocities[:, :-1]).square().sum((-1, -2))
    assert result["straightness"] == pytest.approx(change.mean().item(), rel=1e-5)
    assert result["straightness"] > 1e-3  # a free flow bends: the number is not the constant flow's 0
    assert result["straightness_relative"] == pytest.approx((change.mean() / (end - noise).square().sum(-1).mean()).item(), rel=1e-5)
    assert result["flow_noise_sensitivity"] == pytest.approx(flow_jac.square().sum((-1, -2)).mean().item(), rel=1e-5)
    assert result["one_step_noise_sensitivity"] == pytest.approx(actor_jac.square().sum((-1, -2)).mean().item(), rel=1e-5)
    assert result["action_mse"] == pytest.approx((end.clamp(-1, 1) - action).square().mean().item(), rel=1e-5)
    results = [dict(result, run="r", variant=v, step=1, jacobian_weight=w) for v, w in (("pql", 0.015), ("fql", 0.0))]
    png = plot(results, tmp_path / "d.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and int.from_bytes(png[16:20], "big") == 1560 and int.from_bytes(png[20:24], "big") == 432  # 13 x 3.6 in at 120 dpi
    table = to_markdown(results).splitlines()
    j, fit = result["jacobian_norm_sq"], result["flow_loss"]
    assert table[2] == (f"| r | pql | 0.015 | 1 | {j[0]:.2f} / {j[1]:.2f} / {j[2]:.2f} | {fit[1]:.3f} / {fit[2]:.3f} | "
                        f"{result['straightness']:.3f} ({result['straightness_relative']:.3f}) | "
                        f"{result['flow_noise_sensitivity']:.3f} / {result['one_step_noise_sensitivity']:.3f} | {result['action_mse']:.4f} |")
    assert len(table) == 4 and table[3].startswith("| r | fql | 0.0 | 1 |")
