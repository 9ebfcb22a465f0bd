import math

import pytest
import torch
from helpers import ACT, OBS, make_batch
from torchrl.objectives import FQLLoss, SoftUpdate

from torchrl_pql import PQLLoss, make_pql_networks
from torchrl_pql.update import NonFiniteError, make_update


def build(seed=0, hidden=(32, 32), fused=True, loss_cls=PQLLoss):
    torch.manual_seed(seed)
    loss = loss_cls(*make_pql_networks(OBS, ACT, hidden_sizes=hidden), alpha=10.0)
    loss.make_value_estimator(gamma=0.99)
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-3, fused=fused or None)
    return loss, optimizer, SoftUpdate(loss, tau=0.005)


def snapshot(loss):
    return {k: v.detach().clone() for k, v in loss.state_dict().items()}


def test_update_is_loss_backward_optimizer_and_target_step():
    # make_update's step equals the same step written out by hand (torchrl's recipe).
    batch = make_batch()
    loss, optimizer, target = build()
    update = make_update(loss, optimizer, target, compile=False)
    torch.manual_seed(1)
    out = update(batch.clone())

    ref_loss, ref_optimizer, ref_target = build()
    torch.manual_seed(1)
    losses = ref_loss(batch.clone())
    sum(losses[k] for k in ref_loss.out_keys).backward()
    norm = torch.nn.utils.get_total_norm([p.grad for p in ref_loss.parameters() if p.grad is not None])
    ref_optimizer.step()
    ref_target.step()
    for key in ref_loss.out_keys:
        assert torch.equal(out[key], losses[key]), key
    assert torch.equal(out["grad_norm"], norm)
    mine, ref = snapshot(loss), snapshot(ref_loss)
    assert all(torch.equal(mine[k], ref[k]) for k in ref)
    assert not out["loss_flow"].requires_grad


def test_no_host_synchronisation_between_boundaries(monkeypatch):
    loss, optimizer, target = build()
    update = make_update(loss, optimizer, target, compile=False)
    batch = make_batch()
    update(batch)  # the optimizer's state is made on the first step
    reads = []
    for name in ("item", "tolist", "__bool__", "__float__", "__int__", "__index__"):
        original = getattr(torch.Tensor, name)

        def counted(self, *args, _original=original, _name=name, **kwargs):
            reads.append(_name)
            return _original(self, *args, **kwargs)

        monkeypatch.setattr(torch.Tensor, name, counted)
    for _ in range(50):
        update(batch)
    monkeypatch.undo()
    assert reads == []
    update.check()  # the boundary's single read


@pytest.mark.parametrize("fused", [True, False])
def test_a_non_finite_step_changes_nothing_and_is_named_at_the_boundary(fused):
    loss, optimizer, target = build(fused=fused)
    update = make_update(loss, optimizer, target, compile=False)
    good, bad = make_batch(), make_batch()
    bad["next", "reward"][3] = math.inf
    update.start_at(10)
    update(good)
    update(good)
    params = snapshot(loss)
    moments = {k: v.clone() for k, v in optimizer.state[next(iter(loss.parameters()))].items()}
    update(bad)  # step 13
    after = snapshot(loss)
    online = [k for k in params if not k.startswith("target_")]
    assert all(torch.equal(params[k], after[k]) for k in online)  # the skipped step moved no weight
    state = optimizer.state[next(iter(loss.parameters()))]
    assert all(torch.equal(moments[k], state[k]) for k in moments)  # nor Adam's moments or step count
    update(good)  # the run goes on until the boundary reads the record, taking no optimizer step
    latest = snapshot(loss)
    assert all(torch.equal(params[k], latest[k]) for k in online)
    assert all(torch.isfinite(v).all() for v in latest.values() if v.is_floating_point())
    with pytest.raises(NonFiniteError, match=r"step 13: loss 'loss_qvalue' is \[inf\] \(not finite\); the weights are those after step 12"):
        update.check()


def test_an_infinite_gradient_norm_is_named(monkeypatch):
    loss, optimizer, target = build()
    update = make_update(loss, optimizer, target, compile=False)
    update(make_batch())
    monkeypatch.setattr(torch.nn.utils, "get_total_norm", lambda grads: torch.tensor(math.inf))
    update(make_batch())
    with pytest.raises(NonFiniteError, match=r"step 2: 'gradient norm' is \[inf\]"):
        update.check()


def test_precompile_leaves_no_trace():
    batch = make_batch()
    loss, optimizer, target = build()
    update = make_update(loss, optimizer, target, compile=False)
    params = snapshot(loss)
    update.start_at(7)
    torch.manual_seed(3)
    rng = torch.get_rng_state()
    assert update.precompile(batch, calls=3) is None
    assert int(update.step) == 7 and int(update.first_bad_step) == 0
    update.start_at(0)
    assert torch.equal(torch.get_rng_state(), rng)
    assert all(torch.equal(params[k], v) for k, v in snapshot(loss).items())
    first = update(batch)

    fresh_loss, fresh_optimizer, fresh_target = build()
    torch.manual_seed(3)
    fresh = make_update(fresh_loss, fresh_optimizer, fresh_target, compile=False)(batch)
    for key in loss.out_keys:
        assert torch.equal(first[key], fresh[key]), key
    assert all(torch.equal(v, snapshot(fresh_loss)[k]) for k, v in snapshot(loss).items())


def test_precompile_calls_the_update_on_the_keys_a_sampled_batch_has():
    # the loss adds "td_error" to the batch it is given; a compiled update guards on the batch's keys, so a warm-up
    # call on the grown batch would compile a graph that training never uses
    batch = make_batch()
    keys = sorted(batch.keys(True, True), key=str)
    loss, optimizer, target = build()
    update = make_update(loss, optimizer, target, compile=False)
    seen, real = [], update._function
    update._function = lambda b: (seen.append(sorted(b.keys(True, True), key=str)), real(b))[1]
    assert update.precompile(batch, calls=2) is None
    assert seen == [keys, keys] and sorted(batch.keys(True, True), key=str) == keys


def test_cudagraphs_need_cuda_and_a_capturable_optimizer_and_scopes_are_named():
    loss, optimizer, target = build()
    with pytest.raises(ValueError, match="cudagraphs=True needs the loss on a CUDA device"):
        make_update(loss, optimizer, target, cudagraphs=True)
    with pytest.raises(ValueError, match="scope must be one of .* got 'all'"):
        make_update(loss, optimizer, target, scope="all")


def test_works_for_torchrls_fqlloss():
    loss, optimizer, target = build(loss_cls=FQLLoss)
    out = make_update(loss, optimizer, target, compile=False)(make_batch())
    assert set(loss.out_keys) <= set(out.keys()) and "grad_norm" in out.keys()


def _pseudo_noise(shape, *, dtype=None, device=None, uniform=False):
    """A deterministic stand-in for a random draw: a function of the shape only."""
    n = math.prod(shape)
    base = torch.arange(n, dtype=dtype or torch.get_default_dtype(), device=device)
    values = torch.sin(base * 0.7311 + n * 0.013).reshape(shape)
    return 0.01 + 0.98 * (values + 1) / 2 if uniform else 1.7 * values


def _pseudo_dirichlet(concentration):
    """The stand-in for the time sampler's Beta draw (torch's Dirichlet op on ``[alpha, beta]``)."""
    time = _pseudo_noise(tuple(concentration.shape[:-1]), dtype=concentration.dtype, device=concentration.device, uniform=True)
    return torch.stack([time, 1 - time], -1)


def _deterministic_draws(monkeypatch):
    monkeypatch.setattr(torch, "randn_like", lambda x: _pseudo_noise(x.shape, dtype=x.dtype, device=x.device))
    monkeypatch.setattr(torch, "rand_like", lambda x: _pseudo_noise(x.shape, dtype=x.dtype, device=x.device, uniform=True))
    monkeypatch.setattr(torch, "randn", lambda shape, device=None, dtype=None: _pseudo_noise(tuple(shape), dtype=dtype, device=device))
    monkeypatch.setattr(torch, "_sample_dirichlet", _pseudo_dirichlet)


def _history(batches, steps, **kwargs):
    """``steps`` updates of a fresh ``[16, 16]`` PQL on the batches in turn (a copy each: the loss writes into it)."""
    loss, optimizer, target = build(hidden=(16, 16))
    update = make_update(loss, optimizer, target, **kwargs)
    return [update(batches[i % len(batches)].clone()) for i in range(steps)], (update, loss, optimizer)


@pytest.mark.slow
def test_compiled_update_matches_eager_over_200_steps(monkeypatch):
    # Compiled code draws its random numbers in another order than eager code (inductor schedules
    # the draws), so the draws are replaced by deterministic stand-ins, the same in both runs;
    # then the losses and the weights agree to float rounding after 200 steps.
    batches = [make_batch(seed=s) for s in range(4)]
    _deterministic_draws(monkeypatch)
    results = []
    for compile in (False, True):
        history, (_, loss, _) = _history(batches, 200, compile=compile)
        results.append(({k: torch.stack([h[k] for h in history]) for k in loss.out_keys}, snapshot(loss)))
    (eager, eager_params), (compiled, compiled_params) = results
    for key in eager:
        torch.testing.assert_close(compiled[key], eager[key], rtol=1e-3, atol=1e-5, msg=key)
    for key in eager_params:
        torch.testing.assert_close(compiled_params[key], eager_params[key], rtol=1e-3, atol=1e-5, msg=key)


@pytest.mark.slow
def test_one_graph_scope_matches_eager_writes_td_error_and_skips_a_non_finite_step(monkeypatch):
    # scope="graph": one compiled graph per batch signature (torch.func gradient), the optimizer eager after it.
    # Deterministic draws as above; one compile serves every check (the bad batch has the same signature).
    batches = [make_batch(seed=s) for s in range(4)]
    _deterministic_draws(monkeypatch)
    runs = []
    for compile in (False, True):
        history, (update, loss, optimizer) = _history(batches, 40, compile=compile, scope="graph")
        written = batches[0].clone()
        history.append(update(written))
        runs.append((history, snapshot(loss), written, update, loss, optimizer))
    (eager, eager_params, eager_batch, *_), (compiled, compiled_params, batch, update, loss, optimizer) = runs
    assert sorted(compiled[0].keys()) == sorted(eager[0].keys())
    for key in eager[0].keys():
        torch.testing.assert_close(torch.stack([h[key] for h in compiled]), torch.stack([h[key] for h in eager]),
                                   rtol=1e-3, atol=1e-5, msg=key)
    for key in eager_params:
        torch.testing.assert_close(compiled_params[key], eager_params[key], rtol=1e-3, atol=1e-5, msg=key)
    assert set(batch.keys(True, True)) - set(batches[0].keys(True, True)) == {"td_error"}  # the loss's priorities
    torch.testing.assert_close(batch["td_error"], eager_batch["td_error"], rtol=1e-3, atol=1e-5)

    reads = []
    for name in ("item", "tolist", "__bool__", "__float__", "__int__", "__index__"):
        monkeypatch.setattr(torch.Tensor, name, lambda self, *a, _name=name, _original=getattr(torch.Tensor, name), **k:
                            (reads.append(_name), _original(self, *a, **k))[1])
    for i in range(5):
        update(batches[i % 4].clone())
    monkeypatch.undo()
    assert reads == []  # none between boundaries, as in the other scopes

    bad = batches[1].clone()
    bad["next", "reward"][3] = math.inf
    params = snapshot(loss)
    moments = {k: v.clone() for k, v in optimizer.state[next(iter(loss.parameters()))].items()}
    update(bad)  # step 47
    after = snapshot(loss)
    online = [k for k in params if not k.startswith("target_")]
    assert all(torch.equal(params[k], after[k]) for k in online)
    state = optimizer.state[next(iter(loss.parameters()))]
    assert all(torch.equal(moments[k], state[k]) for k in moments)
    with pytest.raises(NonFiniteError, match=r"step 47: loss 'loss_qvalue' is \[inf\] \(not finite\)"):
        update.check()


def test_one_graph_scope_traces_a_batch_laid_out_otherwise_anew(monkeypatch):
    # Inductor's code is specialized to its inputs' strides and no dynamo guard checks them: the batch signature does.
    from torchrl_pql.update import _OneGraph

    monkeypatch.setattr(_OneGraph, "_compile", lambda self, traced, example: traced)  # the traced graph, run eagerly
    batch = make_batch()
    column_major = batch.clone().set("observation", batch["observation"].t().contiguous().t())  # the same values
    outs, graphs = [], []
    for second in (batch, column_major):
        loss, optimizer, target = build(hidden=(16, 16))
        update = make_update(loss, optimizer, target, compile=True, scope="graph")
        update(batch.clone())
        torch.manual_seed(3)
        outs.append(update(second.clone()))
        graphs.append(len(update._function.graphs))
    assert graphs == [1, 2]
    for key in outs[0].keys():
        torch.testing.assert_close(outs[1][key], outs[0][key], msg=key)


def test_one_graph_scope_passes_the_mode_to_inductor_and_obeys_torchs_compile_switch(monkeypatch):
    import torch._inductor

    calls, tags = [], []

    def compile_(gm, example, options=None):
        tags.append(torch.compiler.config.cache_key_tag)  # set while _compat.erf_realized_on_reuse is open
        return calls.append(options) or gm

    monkeypatch.setattr(torch._inductor, "compile", compile_)
    for mode in (None, "max-autotune-no-cudagraphs"):
        loss, optimizer, target = build(hidden=(16, 16))
        make_update(loss, optimizer, target, compile=True, mode=mode, scope="graph")(make_batch())
    assert calls == [{"cpp_wrapper": True}, {**torch._inductor.list_mode_options("max-autotune-no-cudagraphs"), "cpp_wrapper": True}]
    assert tags == ["torchrl_pql.erf_realized_on_reuse"] * 2  # the CPU compile runs with the erf patch open
    loss, optimizer, target = build(hidden=(16, 16))
    with torch._dynamo.config.patch(disable=True):  # what TORCH_COMPILE_DISABLE=1 sets
        out = make_update(loss, optimizer, target, compile=True, scope="graph")(make_batch())
    assert len(calls) == 2 and torch.isfinite(out["loss_flow"])  # traced and run, not compiled


class _BranchingLoss(PQLLoss):
    def forward(self, tensordict):
        if tensordict["next", "reward"].sum() > 0:  # a host read: the graph would hold one branch
            return super().forward(tensordict)
        return super().forward(tensordict)


def test_one_graph_scope_names_a_loss_it_cannot_trace():
    loss, optimizer, target = build(loss_cls=_BranchingLoss)
    update = make_update(loss, optimizer, target, compile=True, scope="graph")
    params = snapshot(loss)
    with pytest.raises(RuntimeError, match=r"scope='graph'\): _BranchingLoss could not be traced into one graph .*scope='update'"):
        update(make_batch())
    assert all(torch.equal(params[k], v) for k, v in snapshot(loss).items())
