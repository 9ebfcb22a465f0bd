import pytest
import torch
from helpers import ACT, OBS, make_batch
from helpers import BATCH as BATCH_ROWS
from tensordict import TensorDict
from torchrl.objectives import FQLLoss, SoftUpdate

from torchrl_pql import VARIANTS, BetaTimeSampler, JacobianRegularizer, PQLLoss, make_pql_networks


def make_loss(networks, **kwargs):
    loss = PQLLoss(*networks, **kwargs)
    loss.make_value_estimator(gamma=0.99)
    return loss


def grads_of(module):
    return {name: p.grad for name, p in module.named_parameters()}


OWNERS = {
    "loss_flow": "flow_policy_params",
    "loss_pde": "flow_policy_params",
    "loss_actor": "actor_network_params",
    "loss_qvalue": "qvalue_network_params",
}


@pytest.mark.parametrize("penalty", [{}, {"target": "endpoint"}, {"time_power": 2.0}], ids=["velocity", "endpoint", "time_power"])
@pytest.mark.parametrize("time", ["uniform", "shared"])
@pytest.mark.parametrize("key", list(OWNERS))
def test_each_loss_reaches_only_its_network(networks, batch, key, time, penalty):
    loss = make_loss(networks, jacobian_regularizer=JacobianRegularizer(time=time, **penalty))
    out = loss(batch)
    out[key].backward()
    for name, param in loss.named_parameters():
        own = name.startswith(OWNERS[key])
        has_grad = param.grad is not None and param.grad.abs().sum() > 0
        if own and param.ndim == 2:
            assert has_grad, f"{key} gave no gradient to {name}"
        if not own:
            assert not has_grad, f"{key} leaked a gradient into {name}"


def test_every_parameter_gets_a_gradient_targets_none(networks, batch):
    # Not just a gradient slot: a finite, non-zero gradient for every parameter, each of the two
    # stacked critics' included (a term cut from the graph, or one critic left out of the critic
    # loss, leaves zeros), and none for the target critics.
    loss = make_loss(networks)
    out = loss(batch)
    sum(out[k] for k in loss.out_keys).backward()
    for name, param in loss.named_parameters():
        assert param.grad is not None and torch.isfinite(param.grad).all(), name
        slices = param.grad if name.startswith("qvalue_network_params") else [param.grad]  # [2, ...]: one per critic
        assert len(slices) == (2 if name.startswith("qvalue") else 1)
        assert all(g.abs().sum() > 0 for g in slices), f"{name} got a zero gradient"
    for name, param in loss.target_qvalue_network_params.items(True, True):
        assert param.grad is None and not param.requires_grad, name


def test_outputs_and_diagnostics(networks, batch):
    loss = make_loss(networks)
    out = loss(batch.clone())
    assert set(loss.out_keys) == {"loss_flow", "loss_pde", "loss_actor", "loss_qvalue"}
    for key in ["loss_flow", "loss_pde", "loss_actor", "loss_qvalue", "jacobian_norm_sq", "time_weight"]:
        assert out[key].shape == () and torch.isfinite(out[key]), key
    for key in ["jacobian_norm_sq", "time_weight", "distillation_loss", "q_loss", "target_value"]:
        assert not out[key].requires_grad, key
    # lambda weighs the penalty's mean over the action coordinates, as the flow loss averages them.
    torch.testing.assert_close(out["loss_pde"], 0.015 * out["jacobian_norm_sq"] / ACT)


def test_matches_fql_when_both_pieces_are_off(networks, batch):
    fql = FQLLoss(*networks)
    fql.make_value_estimator(gamma=0.99)
    pql = make_loss(networks, time_sampler=None, jacobian_regularizer=None)
    pql.load_state_dict(fql.state_dict())
    torch.manual_seed(7)
    expected = fql(batch.clone())
    torch.manual_seed(7)
    actual = pql(batch.clone())
    assert set(actual.keys()) == set(expected.keys())
    assert "loss_pde" not in pql.out_keys
    for key in expected.keys():
        assert torch.equal(actual[key], expected[key]), key


def test_beta_time_changes_only_the_flow_term(networks, batch):
    # Uniform Beta(1, 1) with no weighting is FQL's flow loss in distribution, not in draws;
    # with weighting "none" and a seed, the actor and critic terms equal FQL's.
    fql = make_loss(networks, time_sampler=None, jacobian_regularizer=None)
    pql = make_loss(networks, time_sampler=BetaTimeSampler(1.0, weighting="none"), jacobian_regularizer=None)
    pql.load_state_dict(fql.state_dict())
    torch.manual_seed(1)
    a = fql(batch.clone())
    torch.manual_seed(1)
    b = pql(batch.clone())
    assert torch.equal(a["loss_flow"], b["loss_flow"])  # Beta(1, 1) draws with torch.rand
    assert torch.equal(a["loss_qvalue"], b["loss_qvalue"])
    # The paper's Beta(3, 3) with its weight: the flow term changes, the actor and critic terms do not.
    paper = make_loss(networks, time_sampler=BetaTimeSampler(3.0), jacobian_regularizer=None)
    paper.load_state_dict(fql.state_dict())
    for method in ("flow_loss", "actor_loss", "qvalue_loss"):
        torch.manual_seed(2)
        ours = getattr(paper, method)(batch.clone())
        torch.manual_seed(2)
        theirs = getattr(fql, method)(batch.clone())
        ours, theirs = (x[0] if isinstance(x, tuple) else x for x in (ours, theirs))
        assert torch.equal(ours, theirs) == (method != "flow_loss"), method


def _jvp(loss, observation, point, time, tangent, create_graph=False):
    """``J tangent`` of the velocity at ``point``, by double backward through plain forward calls
    (torch.autograd.functional.jvp: neither torch.func.jvp nor the package's mlp_jvp)."""
    return torch.autograd.functional.jvp(lambda a: _velocity(loss, observation, a, time), point, tangent,
                                         create_graph=create_graph)[1]


@pytest.mark.parametrize("reduction", ["mean", "sum"])
def test_reductions(networks, batch, reduction):
    per_sample = make_loss(networks, reduction="none")
    loss = make_loss(networks, reduction=reduction)
    loss.load_state_dict(per_sample.state_dict())
    torch.manual_seed(0)
    rows = per_sample(batch.clone())
    torch.manual_seed(0)
    out = loss(batch.clone())
    for key in loss.out_keys:  # the same per-sample terms, reduced as asked
        assert rows[key].shape == batch.batch_size, key
        expected = {"mean": rows[key].mean(), "sum": rows[key].sum()}[reduction]
        assert out[key].shape == expected.shape == (), key
        torch.testing.assert_close(out[key], expected, msg=key)


def test_reduction_none_gives_each_sample_its_own_terms(networks, batch):
    # loss_flow and loss_pde row by row by hand (eq. 11; lambda / d ||J z||^2 at the penalty's own
    # uniform-time interpolant), in forward's order of draws; the actor and critic rows are each
    # their own sample's: changing sample 5 changes row 5 alone.
    loss = make_loss(networks, reduction="none")
    torch.manual_seed(8)
    out = loss(batch.clone())
    torch.manual_seed(8)
    action, observation = batch["action"], batch["observation"]
    flow, *_ = _flow_by_hand(loss, action, observation)
    noise = torch.randn_like(action)
    time = torch.rand_like(action[..., :1])
    probe = torch.randn(1, *action.shape)[0]
    penalty = _jvp(loss, observation, (1 - time) * noise + time * action, time, probe).square().sum(-1)
    torch.testing.assert_close(out["loss_flow"], flow)
    torch.testing.assert_close(out["loss_pde"], 0.015 / ACT * penalty)
    assert out["loss_flow"].shape == out["loss_pde"].shape == (BATCH_ROWS,)
    changed = batch.clone()
    changed["observation"][5] += 1.0
    changed["next", "reward"][5] += 1.0
    torch.manual_seed(8)
    other = loss(changed)
    for key in loss.out_keys:
        differs = (other[key] != out[key]).nonzero().flatten().tolist()
        assert differs == [5], (key, differs)


def test_diagnostics_are_batch_means_whatever_the_reduction(networks, batch):
    # jacobian_norm_sq and time_weight are means over the batch in every reduction (a "sum"
    # loss does not report a 16 times larger ||J||^2); the loss terms follow the reduction.
    losses = {r: make_loss(networks, reduction=r) for r in ("none", "mean", "sum")}
    outs = {}
    for reduction, loss in losses.items():
        torch.manual_seed(0)
        outs[reduction] = loss(batch.clone())
    for key in ("jacobian_norm_sq", "time_weight"):
        assert outs["none"][key].shape == (), key
        assert torch.equal(outs["none"][key], outs["mean"][key]) and torch.equal(outs["sum"][key], outs["mean"][key]), key
    torch.testing.assert_close(outs["mean"]["loss_pde"], 0.015 / ACT * outs["sum"]["jacobian_norm_sq"])
    torch.testing.assert_close(outs["sum"]["loss_pde"], BATCH_ROWS * 0.015 / ACT * outs["sum"]["jacobian_norm_sq"])
    torch.testing.assert_close(outs["none"]["loss_pde"].mean() * ACT / 0.015, outs["none"]["jacobian_norm_sq"])


def test_state_dict_round_trip(networks, batch):
    loss = make_loss(networks)
    other = make_loss(make_pql_networks(OBS, ACT, hidden_sizes=[32, 32]))
    other.load_state_dict(loss.state_dict())
    torch.manual_seed(0)
    a = loss(batch.clone())
    torch.manual_seed(0)
    b = other(batch.clone())
    for key in loss.out_keys:
        assert torch.equal(a[key], b[key])


def test_reset_parameters(networks, batch):
    # Every element of every Linear weight and bias of the flow, the actor and both critics is
    # redrawn (torch's default init: biases too); LayerNorm's ones and zeros and the action
    # bounds stay; the two critics stay distinct.
    loss = make_loss(networks)
    before = {k: v.detach().clone() for k, v in loss.state_dict().items()}
    loss.reset_parameters_recursive()
    after = loss.state_dict()
    flow, actor, critics = networks
    checked = 0
    for group, network in (("flow_policy_params", flow), ("actor_network_params", actor), ("qvalue_network_params", critics[0])):
        linear = {name for name, module in network.named_modules() if isinstance(module, torch.nn.Linear)}
        for key in [k for k in before if k.startswith(group + ".")]:
            if key[len(group) + 1:].rsplit(".", 1)[0] in linear:
                assert (before[key] != after[key]).all(), f"{key}: not every element was redrawn"
                checked += 1
            else:
                assert torch.equal(before[key], after[key]), f"{key} changed"
    assert checked == 6 + 6 + 6  # three Linear layers (weight, bias) per network
    critic = after["qvalue_network_params.module.network.0.weight"]
    assert not torch.equal(critic[0], critic[1])


def test_set_keys(networks):
    torch.manual_seed(0)
    flow, actor, critics = make_pql_networks(OBS, ACT, hidden_sizes=[16], observation_key="obs", action_key="act")
    loss = make_loss((flow, actor, critics))
    loss.set_keys(action="act", reward="rew", done="fin", terminated="term", priority="prio")
    td = make_batch().rename_key_("observation", "obs").rename_key_("action", "act")
    td["next"].rename_key_("observation", "obs").rename_key_("reward", "rew").rename_key_("done", "fin")
    td["next"].rename_key_("terminated", "term")
    out = loss(td)
    assert "prio" in td.keys()
    assert torch.isfinite(out["loss_qvalue"])
    assert loss.value_estimator.tensor_keys.reward == "rew"
    assert set(loss.in_keys) == {"act", "obs", ("next", "obs"), ("next", "rew"), ("next", "fin"), ("next", "term")}
    with pytest.raises(ValueError):
        loss.set_keys(not_a_key="x")


def test_call_without_tensordict(networks, batch):
    loss = make_loss(networks)
    kwargs = {"_".join(k) if isinstance(k, tuple) else k: batch.get(k) for k in loss.in_keys}
    torch.manual_seed(0)
    outputs = loss(**kwargs)
    torch.manual_seed(0)
    expected = loss(batch.clone())
    assert len(outputs) == len(loss.out_keys)
    for key, value in zip(loss.out_keys, outputs):
        assert torch.equal(value, expected[key]), key


def test_input_only_gains_keys(networks, batch):
    loss = make_loss(networks)
    before = batch.clone()
    loss(batch)
    for key in before.keys(True, True):
        assert torch.equal(before[key], batch[key])
    assert set(batch.keys(True, True)) - set(before.keys(True, True)) == {"td_error"}


def test_soft_update_attaches_and_moves_targets(networks, batch):
    # One step of SoftUpdate(tau) moves every target to (1 - tau) target + tau critic, exactly,
    # and touches nothing else (tau != 0.5, so that tau and 1 - tau cannot be confused).
    loss = make_loss(networks)
    updater = SoftUpdate(loss, tau=0.25)
    target = loss.target_qvalue_network_params.detach().clone()
    optim = torch.optim.Adam(loss.parameters(), 1e-2)
    out = loss(batch)
    sum(out[k] for k in loss.out_keys).backward()
    optim.step()
    critics, others = loss.qvalue_network_params.detach().clone(), loss.flow_policy_params.detach().clone()
    assert not (critics == target).all()  # the step moved the critics away from the targets
    updater.step()
    moved = loss.target_qvalue_network_params.detach()
    for key in target.keys(True, True):
        torch.testing.assert_close(moved[key], 0.75 * target[key] + 0.25 * critics[key], msg=str(key))
    assert (loss.qvalue_network_params.detach() == critics).all() and (loss.flow_policy_params.detach() == others).all()


def test_vmap_and_loop_critics_agree(networks, batch):
    loss = make_loss(networks)
    td = batch.select("observation", "action")
    vmapped = loss.qvalue_vmap(td, loss.qvalue_network_params)["state_action_value"]
    looped = []
    for i in range(2):
        with loss.qvalue_network_params[i].to_module(loss.qvalue_network):
            looped.append(loss.qvalue_network(td.clone())["state_action_value"])
    torch.testing.assert_close(vmapped, torch.stack(looped))


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_variants(networks, batch, variant):
    loss = PQLLoss.from_variant(variant, *networks)
    loss.make_value_estimator(gamma=0.99)
    spec = VARIANTS[variant]
    assert (loss.time_sampler is not None) == spec["beta_time"]
    assert (loss.jacobian_regularizer is None) == (spec["penalty"] is None)
    if spec["penalty"] is not None:
        assert loss.jacobian_regularizer.penalty == spec["penalty"]
    torch.manual_seed(0)
    out = loss(batch.clone())
    total = sum(out[k] for k in loss.out_keys)
    assert torch.isfinite(total)
    total.backward()
    assert ("loss_pde" in out.keys()) == (spec["penalty"] is not None)
    assert ("time_weight" in out.keys()) == spec["beta_time"]
    # each variant differs from its neighbour in its own piece only: Beta time changes the flow
    # term, the penalty adds loss_pde and leaves the flow term as it is (seeded alike)
    twin = {"pql": "no_pde", "uniform_time": "fql", "divergence": "no_pde", "no_pde": "fql", "fql": None}[variant]
    if twin is not None:
        other = PQLLoss.from_variant(twin, *networks)
        other.make_value_estimator(gamma=0.99)
        torch.manual_seed(0)
        theirs = other(batch.clone())
        same_flow = spec["beta_time"] == VARIANTS[twin]["beta_time"]
        assert torch.equal(out["loss_flow"], theirs["loss_flow"]) == same_flow, (variant, twin)


@pytest.mark.parametrize("time", ["uniform", "shared"])
def test_shared_and_uniform_time_both_give_gradients(networks, batch, time):
    # loss_pde and its gradient are the hand-built lambda / d mean ||J z||^2 (J z by double
    # backward through plain forward calls) at forward's interpolant: its own uniform t and
    # noise, or the flow term's Beta t and noise (shared); one Gaussian probe each.
    loss = make_loss(networks, jacobian_regularizer=JacobianRegularizer(weight=1.0, time=time))
    params = [p for p in loss.flow_policy_params.values(True, True) if p.requires_grad]
    torch.manual_seed(6)
    got = torch.autograd.grad(loss(batch.clone())["loss_pde"], params, allow_unused=True)
    torch.manual_seed(6)
    action, observation = batch["action"], batch["observation"]
    noise = torch.randn_like(action)
    t, _ = loss.time_sampler.sample(action[..., :1].shape)
    if time == "uniform":
        noise, t = torch.randn_like(action), torch.rand_like(action[..., :1])
    probe = torch.randn(1, *action.shape)[0]
    jz = _jvp(loss, observation, (1 - t) * noise + t * action, t, probe, create_graph=True)
    hand = jz.square().sum(-1).mean() / ACT
    want = torch.autograd.grad(hand, params, allow_unused=True)
    for param, g, w in zip(params, got, want):
        torch.testing.assert_close(torch.zeros_like(param) if g is None else g, torch.zeros_like(param) if w is None else w)
        if param.ndim == 2:  # weights only: the output bias does not enter the Jacobian
            assert g is not None and g.abs().sum() > 0


def test_errors_name_the_fault(networks, batch):
    loss = make_loss(networks)
    with pytest.raises(KeyError, match="'next', 'reward'"):
        loss(batch.exclude(("next", "reward")))
    bad = batch.clone()
    bad["action"] = torch.zeros(batch.shape[0], ACT + 1)
    with pytest.raises(ValueError, match="action.*4 coordinates.*expects 3"):
        loss(bad)
    with pytest.raises(ValueError, match="unknown variant 'bogus'"):
        PQLLoss.from_variant("bogus", *networks)
    with pytest.raises(ValueError, match="reduction"):
        PQLLoss(*networks, reduction="avg")
    with pytest.raises(TypeError, match="time_sampler"):
        PQLLoss(*networks, time_sampler="beta")


@pytest.mark.parametrize("time", ["shared", "uniform"])
def test_batch_dims_beyond_one(networks, time):
    loss = make_loss(networks, reduction="none", jacobian_regularizer=JacobianRegularizer(time=time))
    flat = make_batch(batch=12)
    torch.manual_seed(0)
    out = loss(flat.reshape(3, 4))
    torch.manual_seed(0)
    reference = loss(flat)
    for key in loss.out_keys:  # a [3, 4] batch is the 12 rows, laid out in 3 x 4
        assert out[key].shape == (3, 4), key
        torch.testing.assert_close(out[key].reshape(-1), reference[key], msg=key)


@pytest.mark.slow
def test_torch_compile_matches_eager(networks, batch, monkeypatch):
    # With the MLP fast path the whole loss, JVP included, compiles (forward-mode AD would not:
    # inductor in torch 2.13 fails on it through nn.Linear, so the generic path runs eagerly).
    import torch._inductor.config as inductor_config

    import torchrl_pql.jacobian as jacobian

    def no_generic_path(*args):
        raise AssertionError("the generic torch.func.jvp path ran")

    monkeypatch.setattr(jacobian, "_func_jvp", no_generic_path)
    # The exact shared-time penalty draws nothing beyond the flow loss's noise and time, so the
    # flow terms see the same numbers compiled and eager (later draws may come in another order).
    loss = make_loss(networks, jacobian_regularizer=JacobianRegularizer(estimator="exact", time="shared"))
    torch.manual_seed(0)
    eager = loss(batch.clone())
    torch.manual_seed(0)
    # eager's random draws; config.patch restores the option (monkeypatch deleted it afterwards,
    # and every later compilation in the process failed)
    with inductor_config.patch(fallback_random=True):
        compiled = torch.compile(loss)(batch.clone())
    for key in ("loss_flow", "loss_pde", "jacobian_norm_sq"):
        torch.testing.assert_close(compiled[key], eager[key], rtol=1e-4, atol=1e-6)
    default = make_loss(networks)  # the default (Hutchinson, uniform time) compiles too
    out = torch.compile(default)(batch.clone())
    total = sum(out[k] for k in default.out_keys)
    assert torch.isfinite(total)
    total.backward()
    assert all(p.grad is not None for p in default.flow_policy_params.values(True, True) if p.ndim == 2)


def test_jacobian_batch_fraction_uses_the_first_rows(networks, batch):
    loss = PQLLoss.from_variant("pql", *networks, jacobian_regularizer={"batch_fraction": 0.25}, reduction="none")
    loss.make_value_estimator(gamma=0.99)

    def pde(td):
        torch.manual_seed(1)
        return loss(td.clone())["loss_pde"]

    base = pde(batch)
    assert base.shape == (16,) and (base[4:] == 0).all() and (base[:4] > 0).all()
    later, first = batch.clone(), batch.clone()
    later["observation"][10] += 1.0
    first["observation"][0] += 1.0
    assert torch.equal(pde(later), base)  # a row outside the sub-batch does not count
    assert not torch.equal(pde(first), base)
    total = PQLLoss.from_variant("pql", *networks, jacobian_regularizer={"batch_fraction": 0.25})(batch.clone())
    total["loss_pde"].backward()
    assert all(p.grad is not None for p in loss.flow_policy_params.values(True, True) if p.ndim == 2)


@pytest.mark.slow
def test_jacobian_batch_fraction_is_unbiased(networks):
    # Over random batch orders (a replay buffer's), the sub-batch estimate's mean
    # equals the full-batch estimate's: a z-test on the difference of the means.
    torch.manual_seed(0)
    td = make_batch(batch=16)
    losses = {f: PQLLoss.from_variant("pql", *networks, jacobian_regularizer={"batch_fraction": f}) for f in (1.0, 0.25)}
    draws = {f: [] for f in losses}
    with torch.no_grad():
        for _ in range(1500):
            for f, loss in losses.items():
                draws[f].append(loss.pde_loss(td[torch.randperm(16)])[0])
    full, part = (torch.stack(draws[f]) for f in (1.0, 0.25))
    se = (full.var() / len(full) + part.var() / len(part)).sqrt()
    assert ((part.mean() - full.mean()) / se).abs() < 4
    assert part.var() > full.var()  # the price: a noisier estimate


def test_full_norm_penalty_option(networks, batch):
    loss = make_loss(networks, jacobian_regularizer=JacobianRegularizer(per_coordinate=False))
    out = loss(batch.clone())
    torch.testing.assert_close(out["loss_pde"], 0.015 * out["jacobian_norm_sq"])
    assert JacobianRegularizer(0.02).loss_weight(4) == 0.005
    assert JacobianRegularizer(0.02, per_coordinate=False).loss_weight(4) == 0.02


@pytest.mark.parametrize("settings", [dict(), dict(time="shared"), dict(num_probes=2), dict(estimator="exact")])
def test_fast_mlp_jvp_matches_the_generic_path(networks, batch, settings, monkeypatch):
    from torchrl_pql.loss import _VelocityField

    def run():
        torch.manual_seed(0)
        loss = PQLLoss(*networks, jacobian_regularizer=JacobianRegularizer(**settings))
        out = loss(batch.clone())
        params = [p for p in loss.flow_policy_params.values(True, True) if p.requires_grad]
        grads = torch.autograd.grad(out["loss_pde"] + out["loss_flow"], params)
        return out, grads

    results = []
    fast_jvp = _VelocityField.jvp

    def recorded(self, *args):
        results.append(fast_jvp(self, *args))
        return results[-1]

    monkeypatch.setattr(_VelocityField, "jvp", recorded)
    fast, fast_grads = run()
    assert results and all(r is not None for r in results)  # the fast path ran and did not decline
    monkeypatch.setattr(_VelocityField, "jvp", lambda self, *a: None)
    generic, generic_grads = run()
    for key in ("loss_flow", "loss_pde", "jacobian_norm_sq"):
        torch.testing.assert_close(fast[key], generic[key])
    for got, want in zip(fast_grads, generic_grads):
        torch.testing.assert_close(got, want)



def test_fast_jvp_declines_what_it_cannot_reproduce_and_takes_layer_norm(batch):
    # Pruning recomputes the weight in a forward pre-hook, which mlp_jvp would skip: it must take the
    # generic path. LayerNorm's tangent is mlp_jvp's own (torch 2.13 differentiates its JVP of
    # layer_norm wrongly, tests/test_jacobian.py). Both match a plain forward: loss_flow and the exact
    # penalty, rebuilt from calls of the network itself, and the penalty's gradient (LayerNorm's
    # from per-row jacrev, which torch gets right).
    from torch.func import jacrev
    from torch.nn.utils import prune

    from torchrl_pql.loss import _VelocityField

    torch.manual_seed(0)
    pruned = make_pql_networks(OBS, ACT, hidden_sizes=[32, 32])
    prune.l1_unstructured(pruned[0].module.velocity_network[0], "weight", amount=0.5)
    torch.manual_seed(0)
    normed = make_pql_networks(OBS, ACT, hidden_sizes=[32, 32], actor_layer_norm=True)
    action, observation = batch["action"], batch["observation"]
    for networks in (pruned, normed):
        loss = PQLLoss(*networks, jacobian_regularizer=JacobianRegularizer(estimator="exact", time="shared"))
        flow_td = batch.select("observation").clone()
        flow_td.set(loss.time_key, torch.rand(BATCH_ROWS, 1))
        field = _VelocityField(loss, flow_td, action.shape)
        with loss.flow_policy_params.to_module(loss.flow_policy):
            assert (field.jvp(action, torch.randn(1, *action.shape)) is None) is (networks is pruned)
        params = [p for p in loss.flow_policy_params.values(True, True) if p.requires_grad]
        with_grad = networks is pruned
        torch.manual_seed(1)
        out = loss(batch.clone())
        torch.manual_seed(1)
        noise = torch.randn_like(action)
        time, weight = loss.time_sampler.sample(action[..., :1].shape)
        a_t = (1 - time) * noise + time * action
        flow = (weight.squeeze(-1) * (_velocity(loss, observation, a_t, time) - (action - noise)).square().mean(-1)).mean()
        norms = sum(_jvp(loss, observation, a_t, time, e.expand_as(action), create_graph=with_grad).square().sum(-1)
                    for e in torch.eye(ACT))
        torch.testing.assert_close(out["loss_flow"], flow)
        torch.testing.assert_close(out["jacobian_norm_sq"], norms.mean())
        if not with_grad:  # LayerNorm: the true gradient, ||J||_F^2 of each row by jacrev
            norms = torch.stack([jacrev(lambda x, i=i: _velocity(loss, observation[i:i + 1], x[None], time[i:i + 1])[0])(a_t[i])
                                 .square().sum() for i in range(BATCH_ROWS)])
        got = torch.autograd.grad(out["loss_pde"], params, allow_unused=True)  # pruned: weight_orig's, through the mask
        want = torch.autograd.grad(0.015 / ACT * norms.mean(), params, allow_unused=True)
        for param, g, w in zip(params, got, want):
            torch.testing.assert_close(torch.zeros_like(param) if g is None else g, torch.zeros_like(param) if w is None else w)


def test_every_public_fqlloss_method_keeps_its_contract(networks, batch):
    # Against FQLLoss with the same weights and draws: actor_loss and qvalue_loss give FQL's values
    # and metadata (PQL changes the flow term only); flow_loss has FQL's form and, without a time
    # sampler, its value; pde_loss is lambda / d times its jacobian_norm_sq; forward adds keys only.
    loss = make_loss(networks)
    reference = FQLLoss(*make_pql_networks(OBS, ACT, hidden_sizes=[32, 32]))
    reference.make_value_estimator(gamma=0.99)
    reference.load_state_dict(loss.state_dict())
    uniform = make_loss(networks, time_sampler=None)
    uniform.load_state_dict(loss.state_dict())
    for method in ("flow_loss", "actor_loss", "qvalue_loss"):
        torch.manual_seed(9)
        ours = getattr(loss if method != "flow_loss" else uniform, method)(batch.clone())
        torch.manual_seed(9)
        theirs = getattr(reference, method)(batch.clone())
        assert type(ours) is type(theirs), method
        if isinstance(ours, tuple):
            assert len(ours) == len(theirs) == 2 and isinstance(ours[1], dict), method
            assert set(ours[1]) == set(theirs[1]), method
            for key in theirs[1]:
                assert torch.equal(ours[1][key], theirs[1][key]), (method, key)
            ours, theirs = ours[0], theirs[0]
        assert ours.shape == () and torch.equal(ours, theirs), method
    torch.manual_seed(9)
    assert not torch.equal(loss.flow_loss(batch.clone()), uniform.flow_loss(batch.clone()))  # Beta time does change it
    ours, theirs = loss(batch.clone()), reference(batch.clone())
    assert isinstance(ours, TensorDict) and set(ours.keys()) - set(theirs.keys()) == {"loss_pde", "jacobian_norm_sq", "time_weight"}
    assert loss.make_value_estimator(gamma=0.9) is loss and loss.value_estimator.gamma == 0.9
    loss_pde, metadata = loss.pde_loss(batch.clone())
    assert loss_pde.shape == () and set(metadata) == {"jacobian_norm_sq"} and not metadata["jacobian_norm_sq"].requires_grad
    torch.testing.assert_close(loss_pde, 0.015 / ACT * metadata["jacobian_norm_sq"])
    with pytest.raises(RuntimeError, match="no jacobian_regularizer"):
        make_loss(networks, jacobian_regularizer=None).pde_loss(batch)


def _velocity(loss, observation, action, time):
    with loss.flow_policy_params.to_module(loss.flow_policy):
        return loss.flow_policy.module.velocity(observation, action, time)


def _flow_by_hand(loss, action, observation):
    """Eq. 11 per row from the loss's draws in its order (x0, then t ~ Beta(3, 3)): ``w_t mean_d
    (u(s, a_t, t) - (a - x0))^2`` with ``w_t = 30 t^3 (1 - t)``, and ``a_t``, ``t``, ``x0``."""
    noise = torch.randn_like(action)
    time, _ = loss.time_sampler.sample(action[..., :1].shape)
    a_t = (1 - time) * noise + time * action
    weight = 30 * time.squeeze(-1) ** 3 * (1 - time.squeeze(-1))
    return weight * (_velocity(loss, observation, a_t, time) - (action - noise)).square().mean(-1), a_t, time, noise


def test_flow_loss_is_equation_11_rebuilt_by_hand(networks, batch):
    # E_{t ~ Beta(3, 3)} [w_t mean_d (u(s, a_t, t) - (a - x0))^2], a_t = (1 - t) x0 + t a,
    # w_t = t / (1 - t) pdf_Beta(3,3)(t) = 30 t^3 (1 - t): the same draws, in the loss's order.
    loss = make_loss(networks)
    torch.manual_seed(3)
    got = loss.flow_loss(batch)
    torch.manual_seed(3)
    action, observation = batch["action"], batch["observation"]
    rows, a_t, time, noise = _flow_by_hand(loss, action, observation)
    expected = rows.mean()
    torch.testing.assert_close(got, expected)
    assert not torch.allclose(got, (_velocity(loss, observation, a_t, time) - (action - noise)).square().mean())
    beta = torch.distributions.Beta(3.0, 3.0)
    assert beta.log_prob(time).exp().mul(time / (1 - time)).squeeze(-1).allclose(30 * time.squeeze(-1) ** 3 * (1 - time.squeeze(-1)), rtol=1e-4)


@pytest.mark.parametrize("target", ["velocity", "endpoint"])
@pytest.mark.parametrize("time_mode", ["shared", "uniform"])
def test_penalty_is_taken_at_the_interpolant(networks, batch, time_mode, target):
    # With the exact estimator, jacobian_norm_sq is ||du/da_t||_F^2 at a_t = (1 - t) x0 + t a:
    # the flow loss's own t ~ Beta and x0 (shared), or the penalty's own t ~ U(0, 1) and x0 (uniform);
    # with target="endpoint", ||I + (1 - t) du/da_t||_F^2 at the same point and t.
    loss = make_loss(networks, jacobian_regularizer=JacobianRegularizer(estimator="exact", time=time_mode, target=target))
    torch.manual_seed(5)
    out = loss(batch.clone()) if time_mode == "shared" else loss.pde_loss(batch.clone())[1]
    torch.manual_seed(5)
    action, observation = batch["action"], batch["observation"]
    noise = torch.randn_like(action)
    if time_mode == "shared":
        time, _ = loss.time_sampler.sample(action[..., :1].shape)
    else:
        time = torch.rand_like(action[..., :1])
    a_t = (1 - time) * noise + time * action
    norms = []
    for i in range(action.shape[0]):
        jac = torch.autograd.functional.jacobian(lambda a: _velocity(loss, observation[i], a, time[i]), a_t[i])
        if target == "endpoint":
            jac = torch.eye(jac.shape[0]) + (1 - time[i]) * jac
        norms.append(jac.square().sum())
    torch.testing.assert_close(out["jacobian_norm_sq"], torch.stack(norms).mean(), rtol=1e-4, atol=1e-6)


def test_forward_draws_in_the_order_seeded_runs_rely_on(networks, batch):
    # forward = flow term (noise, t), then the uniform-time penalty (its noise, t), then FQL's
    # actor and critic terms: the order of 0.1.0, so a seeded run gives the same numbers.
    loss = make_loss(networks)
    torch.manual_seed(4)
    out = loss(batch.clone())
    torch.manual_seed(4)
    flow = loss.flow_loss(batch.clone())
    pde, _ = loss.pde_loss(batch.clone())
    actor, _ = loss.actor_loss(batch.clone())
    critic, _ = loss.qvalue_loss(batch.clone())
    for key, value in [("loss_flow", flow), ("loss_pde", pde), ("loss_actor", actor), ("loss_qvalue", critic)]:
        assert torch.equal(out[key], value), key
