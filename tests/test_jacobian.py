import pytest
import torch
from torch import nn

from torchrl_pql import JacobianRegularizer


def random_field(d=4, seed=0):
    torch.manual_seed(seed)
    net = nn.Sequential(nn.Linear(d + 2, 32), nn.GELU(), nn.Linear(32, 32), nn.Tanh(), nn.Linear(32, d))
    cond = torch.randn(8, 2)
    return net, (lambda x: net(torch.cat([cond.repeat(x.shape[0] // 8, 1), x], -1))), torch.randn(8, d)




def per_sample_jacobian(net_fn, x):
    rows = []
    for i in range(x.shape[0]):
        def single(xi, i=i):
            full = x.clone()
            full[i] = xi
            return net_fn(full)[i]
        rows.append(torch.autograd.functional.jacobian(single, x[i]))
    return torch.stack(rows)  # [B, d, d]


def assert_unbiased(reg, fn, x, exact, draws=2000):
    """Mean of many independent estimates within 5 standard errors of the exact value."""
    # Row b of repeat k is an independent estimate for sample b: one batched call.
    samples = reg(fn, x.repeat(draws, 1)).detach().view(draws, -1)
    z = (samples.mean(0) - exact) / (samples.std(0) / draws**0.5 + 1e-12)
    assert (z.abs() < 5).all(), z


def test_exact_matches_autograd_jacobian():
    _, fn, x = random_field()
    jac = per_sample_jacobian(fn, x)
    fro = JacobianRegularizer(estimator="exact")(fn, x)
    div = JacobianRegularizer(estimator="exact", penalty="divergence")(fn, x)
    torch.testing.assert_close(fro, jac.square().sum((-1, -2)))
    torch.testing.assert_close(div, jac.diagonal(dim1=-2, dim2=-1).sum(-1).square())


@pytest.mark.parametrize("probe", ["gaussian", "rademacher"])
def test_hutchinson_frobenius_is_unbiased(probe):
    _, fn, x = random_field()
    exact = JacobianRegularizer(estimator="exact")(fn, x).detach()
    torch.manual_seed(1)
    est = JacobianRegularizer(num_probes=4000, probe=probe)(fn, x).detach()
    torch.testing.assert_close(est, exact, rtol=0.08, atol=1e-4)
    # A single probe is noisy per sample but unbiased on average over many draws.
    torch.manual_seed(2)
    assert_unbiased(JacobianRegularizer(num_probes=1, probe=probe), fn, x, exact)


@pytest.mark.parametrize("probe", ["gaussian", "rademacher"])
def test_hutchinson_divergence_is_unbiased(probe):
    _, fn, x = random_field()
    exact = JacobianRegularizer(estimator="exact", penalty="divergence")(fn, x).detach()
    torch.manual_seed(3)
    assert_unbiased(JacobianRegularizer(num_probes=2, probe=probe, penalty="divergence"), fn, x, exact)


@pytest.mark.parametrize("num_probes", [2, 3])
def test_hutchinson_divergence_is_the_mean_over_pairs_of_distinct_probes(num_probes):
    # The estimate is the mean of q_i q_j over the ordered pairs i != j of the probes' q = z^T J z
    # (q_1 q_2 for two probes), the same probes replayed from the seed and J from autograd: never a
    # square of one probe's q, whose mean is (tr J)^2 + 2 ||J_sym||_F^2, biased upwards.
    _, fn, x = random_field()
    reg = JacobianRegularizer(num_probes=num_probes, penalty="divergence")
    torch.manual_seed(4)
    estimate = reg(fn, x).detach()
    torch.manual_seed(4)
    probes = torch.randn(num_probes, *x.shape)
    jac = per_sample_jacobian(fn, x)  # [B, d, d]
    q = torch.einsum("pbi,bij,pbj->pb", probes, jac, probes)
    pairs = [q[i] * q[j] for i in range(num_probes) for j in range(num_probes) if i != j]
    torch.testing.assert_close(estimate, torch.stack(pairs).mean(0))
    assert not torch.allclose(estimate, q.square().mean(0))


def test_value_is_the_forward_pass_and_penalty_is_differentiable():
    net, fn, x = random_field()
    for reg in [JacobianRegularizer(), JacobianRegularizer(num_probes=3), JacobianRegularizer(estimator="exact")]:
        value, penalty = reg.value_and_penalty(fn, x)
        torch.testing.assert_close(value, fn(x))
        assert penalty.shape == (8,) and torch.isfinite(penalty).all()
        net.zero_grad()
        penalty.mean().backward()
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters() if p.ndim == 2)


def test_linear_field_has_known_norm():
    d = 3
    a = torch.randn(d, d)
    fn = lambda x: x @ a.T  # noqa: E731
    x = torch.randn(5, d)
    fro = JacobianRegularizer(estimator="exact")(fn, x)
    torch.testing.assert_close(fro, a.square().sum().expand(5))
    div = JacobianRegularizer(estimator="exact", penalty="divergence")(fn, x)
    torch.testing.assert_close(div, a.trace().square().expand(5))


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"weight": -0.1}, "weight"),
        ({"num_probes": 0}, "num_probes"),
        ({"num_probes": 1.5}, "num_probes"),
        ({"estimator": "bogus"}, "estimator"),
        ({"probe": "bogus"}, "probe"),
        ({"penalty": "bogus"}, "penalty"),
        ({"time": "bogus"}, "time"),
        ({"penalty": "divergence", "num_probes": 1}, "num_probes >= 2"),
        ({"batch_fraction": 0.0}, "batch_fraction"),
        ({"batch_fraction": 1.5}, "batch_fraction"),
        ({"batch_fraction": True}, "batch_fraction"),
        ({"batch_fraction": 0.5, "time": "shared"}, "time='uniform'"),
        ({"per_coordinate": 1}, "per_coordinate"),
    ],
)
def test_invalid_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        JacobianRegularizer(**kwargs)


def test_wrong_shapes_are_named():
    with pytest.raises(ValueError, match=r"\[B, d\]"):
        JacobianRegularizer()(lambda x: x, torch.randn(3))
    with pytest.raises(ValueError, match="fn must map"):
        JacobianRegularizer()(lambda x: x[:, :1], torch.randn(3, 2))


def test_spread_keeps_mean_and_sum():
    reg = JacobianRegularizer(batch_fraction=0.25)
    assert reg.subbatch_size(16) == 4 and reg.subbatch_size(3) == 1 and reg.subbatch_size(1) == 1
    part = torch.tensor([1.0, 2.0, 3.0, 6.0])
    full = reg.spread(part, 16)
    assert full.shape == (16,) and (full[4:] == 0).all()
    assert torch.isclose(full.mean(), part.mean()) and torch.isclose(full.sum(), 16 * part.mean())
    assert reg.spread(part, 4) is part


@pytest.mark.parametrize("approximate", ["none", "tanh"])
@pytest.mark.parametrize("probes", [1, 3])
def test_mlp_jvp_equals_torch_func_jvp(approximate, probes):
    from torch.func import jvp

    from torchrl_pql.jacobian import mlp_jvp, supports_mlp_jvp

    torch.manual_seed(0)
    obs, d, rows = 6, 4, 10
    net = nn.Sequential(
        nn.Linear(obs + d + 1, 32), nn.GELU(approximate), nn.Linear(32, 32), nn.GELU(approximate), nn.Linear(32, d)
    )
    assert supports_mlp_jvp(net)
    s, a, t = torch.randn(rows, obs), torch.randn(rows, d), torch.rand(rows, 1)
    z = torch.randn(probes, rows, d)
    fn = lambda x: net(torch.cat([s, x, t], -1))
    value, jz = mlp_jvp(net, torch.cat([s, a, t], -1), z, slice(obs, obs + d))
    expected = torch.stack([jvp(fn, (a,), (zk,))[1] for zk in z])
    torch.testing.assert_close(value, fn(a))
    torch.testing.assert_close(jz, expected)
    grads = torch.autograd.grad(jz.square().sum() + value.sum(), list(net.parameters()))
    expected_value, _ = jvp(fn, (a,), (z[0],))
    reference = torch.autograd.grad(expected.square().sum() + expected_value.sum(), list(net.parameters()))
    for got, want in zip(grads, reference):
        torch.testing.assert_close(got, want)


def test_mlp_jvp_declines_other_layers():
    from torchrl_pql.jacobian import supports_mlp_jvp

    assert not supports_mlp_jvp(nn.Sequential(nn.Linear(3, 4), nn.Tanh(), nn.Linear(4, 2)))
    assert not supports_mlp_jvp(nn.Sequential(nn.Linear(3, 4), nn.LayerNorm([2, 2]), nn.Linear(4, 2)))  # not the last dim alone
    assert not supports_mlp_jvp(nn.Sequential(nn.GELU(), nn.Linear(3, 2)))
    assert not supports_mlp_jvp(nn.Linear(3, 2))


@pytest.mark.parametrize("affine", [True, False])
def test_mlp_jvp_through_layer_norm_has_the_true_gradient_where_torch_does_not(affine):
    """torch 2.13 differentiates its own JVP of layer_norm wrongly (forward mode and the
    double-backward trick agree with each other, not with finite differences or jacrev);
    mlp_jvp's LayerNorm tangent, in plain ops, has the true gradient."""
    from torch.func import jacrev, jvp

    from torchrl_pql.jacobian import mlp_jvp, supports_mlp_jvp

    torch.manual_seed(0)
    obs, d, rows = 3, 2, 6
    net = nn.Sequential(nn.Linear(obs + d, 8), nn.LayerNorm(8, elementwise_affine=affine), nn.GELU(), nn.Linear(8, d)).double()
    assert supports_mlp_jvp(net)
    s, a, z = torch.randn(rows, obs, dtype=torch.float64), torch.randn(rows, d, dtype=torch.float64), torch.randn(1, rows, d, dtype=torch.float64)
    fn = lambda x: net(torch.cat([s, x], -1))
    weight = net[0].weight
    value, jz = mlp_jvp(net, torch.cat([s, a], -1), z, slice(obs, obs + d))
    torch.testing.assert_close(jz[0], jvp(fn, (a,), (z[0],))[1])  # the same tangent
    ours = torch.autograd.grad(jz.square().sum(), weight)[0]
    per_row = lambda i: jacrev(lambda x: net(torch.cat([s[i], x], -1)))(a[i]) @ z[0, i]
    true = torch.autograd.grad(sum(per_row(i).square().sum() for i in range(rows)), weight)[0]
    torch.testing.assert_close(ours, true)
    forward_mode = torch.autograd.grad(jvp(fn, (a,), (z[0],))[1].square().sum(), weight)[0]
    assert not torch.allclose(forward_mode, true, atol=1e-4)  # torch's own: fails when torch is mended


def test_fn_jvp_method_is_used_and_none_falls_back():
    net, fn, x = random_field()
    calls = []

    class Field:
        def __call__(self, y):
            return fn(y)

        def jvp(self, y, tangents):
            calls.append(tangents.shape)
            return None  # declines: torch.func.jvp is used

    reg = JacobianRegularizer(estimator="exact")
    torch.testing.assert_close(reg(Field(), x), reg(fn, x))
    assert calls == [(4, 8, 4)]


def test_mlp_jvp_accepts_torchrls_mlp_and_sequential_subclasses_but_not_other_forwards():
    from torchrl.modules import MLP

    from torchrl_pql.jacobian import mlp_jvp, supports_mlp_jvp

    class Plain(nn.Sequential):
        pass

    class Rewired(nn.Sequential):
        def forward(self, x):
            return super().forward(2 * x)

    torch.manual_seed(0)
    torchrl_mlp = MLP(in_features=6, out_features=3, num_cells=[8, 8], activation_class=nn.GELU)
    assert supports_mlp_jvp(torchrl_mlp) and supports_mlp_jvp(Plain(nn.Linear(6, 3)))
    assert not supports_mlp_jvp(Rewired(nn.Linear(6, 3)))
    assert not supports_mlp_jvp(MLP(in_features=6, out_features=(3, 1), num_cells=[8], activation_class=nn.GELU))
    assert not supports_mlp_jvp(MLP(in_features=6, out_features=3, num_cells=[8]))  # Tanh, torchrl's default
    x, tangents = torch.randn(5, 6), torch.zeros(2, 5, 3)
    tangents[..., 0] = 1
    value, jz = mlp_jvp(torchrl_mlp, x, tangents, slice(1, 4))
    full = torch.zeros(2, 5, 6)
    full[..., 1:4] = tangents
    expected = torch.func.jvp(torchrl_mlp, (x,), (full[0],))
    torch.testing.assert_close(value, expected[0])
    torch.testing.assert_close(jz[0], expected[1])


def test_pql_says_when_the_penalty_takes_the_slow_path(batch):
    from tensordict.nn import TensorDictModule
    from torchrl.modules import MLP, FlowMatchingPolicy, OneStepPolicy

    from torchrl_pql import PQLLoss

    obs, act = batch["observation"].shape[-1], batch["action"].shape[-1]
    flow = FlowMatchingPolicy(nn.Sequential(nn.Linear(obs + act + 1, 16), nn.Tanh(), nn.Linear(16, act)), act, 10,
                              in_keys=["observation"], out_keys=["action"])
    actor = OneStepPolicy(nn.Linear(obs + act, act), act, in_keys=["observation"], out_keys=["action"])
    critics = [TensorDictModule(MLP(in_features=obs + act, out_features=1, num_cells=[16]), in_keys=["observation", "action"],
                                out_keys=["state_action_value"])
               for _ in range(2)]
    loss = PQLLoss(flow, actor, critics)
    loss.make_value_estimator(gamma=0.99)
    with pytest.warns(RuntimeWarning, match="not a hook-free Linear/GELU/LayerNorm MLP.*torch.func.jvp.*layer_norm is wrong"):
        loss(batch)


# ----------------------------------------------------------------------------- the endpoint target and the time weight


def endpoint_jacobian(fn, x, t):
    """``d/dx [x + (1 - t) fn(x)]`` per row, from torch.autograd.functional.jacobian."""
    return torch.eye(x.shape[-1]) + (1 - t).view(-1, 1, 1) * per_sample_jacobian(fn, x)


def test_endpoint_exact_matches_autograd_jacobian():
    _, fn, x = random_field()
    t = torch.linspace(0.05, 0.95, x.shape[0])
    expected = endpoint_jacobian(fn, x, t).square().sum((-1, -2))
    got = JacobianRegularizer(estimator="exact", target="endpoint")(fn, x, t)
    torch.testing.assert_close(got, expected)
    # The (1 - t) factor matters: without it (or at t = 0 for every row) the value differs.
    no_factor = (torch.eye(x.shape[-1]) + per_sample_jacobian(fn, x)).square().sum((-1, -2))
    assert not torch.allclose(got, no_factor, rtol=1e-2)


@pytest.mark.parametrize("probe", ["gaussian", "rademacher"])
def test_endpoint_hutchinson_is_unbiased(probe):
    _, fn, x = random_field()
    t = torch.linspace(0.05, 0.95, x.shape[0])
    exact = JacobianRegularizer(estimator="exact", target="endpoint")(fn, x, t).detach()
    torch.manual_seed(4)
    reg = JacobianRegularizer(num_probes=1, probe=probe, target="endpoint")
    draws = 2000
    samples = reg(fn, x.repeat(draws, 1), t.repeat(draws)).detach().view(draws, -1)
    z = (samples.mean(0) - exact) / (samples.std(0) / draws**0.5 + 1e-12)
    assert (z.abs() < 5).all(), z


@pytest.mark.parametrize("estimator", ["exact", "hutchinson"])
def test_endpoint_penalty_is_zero_for_the_ideal_flow(estimator):
    # u = (c - a_t) / (1 - t): the endpoint a_t + (1 - t) u = c does not move with a_t.
    d, rows = 3, 6
    c = torch.randn(rows, d)
    t = torch.linspace(0.1, 0.9, rows)
    fn = lambda a: (c - a) / (1 - t).unsqueeze(-1)  # noqa: E731
    x = torch.randn(rows, d)
    penalty = JacobianRegularizer(estimator=estimator, target="endpoint")(fn, x, t)
    torch.testing.assert_close(penalty, torch.zeros(rows), atol=1e-10, rtol=0)
    # The velocity penalty of the same flow is d / (1 - t)^2: largest near t = 1.
    velocity = JacobianRegularizer(estimator="exact")(fn, x)
    torch.testing.assert_close(velocity, d / (1 - t) ** 2)


def test_time_power_weights_each_sample_by_one_minus_t():
    _, fn, x = random_field()
    t = torch.linspace(0.05, 0.95, x.shape[0])
    plain = JacobianRegularizer(estimator="exact")(fn, x)
    weighted = JacobianRegularizer(estimator="exact", time_power=2)(fn, x, t)
    torch.testing.assert_close(weighted, (1 - t) ** 2 * plain)
    both = JacobianRegularizer(estimator="exact", target="endpoint", time_power=1)(fn, x, t)
    torch.testing.assert_close(both, (1 - t) * endpoint_jacobian(fn, x, t).square().sum((-1, -2)))


def test_a_time_dependent_penalty_without_the_time_is_named():
    _, fn, x = random_field()
    for reg in (JacobianRegularizer(target="endpoint"), JacobianRegularizer(time_power=2)):
        with pytest.raises(ValueError, match="needs the time of each of the 8 rows"):
            reg(fn, x)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"target": "bogus"}, "target"),
        ({"target": "endpoint", "penalty": "divergence", "num_probes": 2}, "target='endpoint' needs penalty='frobenius'"),
        ({"time_power": -1}, "time_power"),
        ({"time_power": float("nan")}, "time_power"),
        ({"time_power": True}, "time_power"),
    ],
)
def test_invalid_target_and_time_power(kwargs, match):
    with pytest.raises(ValueError, match=match):
        JacobianRegularizer(**kwargs)


def test_the_fast_jvp_declines_hooks_and_reshaping_mlps_by_torch_s_and_torchrl_s_own_state():
    """has_hooks and supports_mlp_jvp read private state (torch's hook dicts, torchrl MLP's ``_reshape_out``):
    this fails if either library renames it."""
    from torch.nn.modules.module import register_module_forward_pre_hook
    from torchrl.modules import MLP

    from torchrl_pql.jacobian import has_hooks, supports_mlp_jvp

    net = MLP(in_features=4, out_features=2, num_cells=[8], activation_class=nn.GELU)
    assert supports_mlp_jvp(net) and not has_hooks(net)
    handle = net[0].register_forward_hook(lambda module, args, out: out)
    assert has_hooks(net[0]) and not supports_mlp_jvp(net)
    handle.remove()
    handle = register_module_forward_pre_hook(lambda module, args: None)
    try:
        assert has_hooks(net) and not supports_mlp_jvp(net)
    finally:
        handle.remove()
    assert not supports_mlp_jvp(MLP(in_features=4, out_features=(2, 3), num_cells=[8], activation_class=nn.GELU))
